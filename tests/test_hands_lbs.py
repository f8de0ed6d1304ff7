"""LBS and Rodrigues against independent implementations; differentiability."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dytact_core.errors import HandModelError
from dytact_core.hands import PARENTS, HandModel, batch_rodrigues, lbs


def _random_model_arrays(num_v: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    weights = rng.random((num_v, 16)) ** 4
    regressor = rng.random((16, num_v)) * (rng.random((16, num_v)) < 0.3)
    regressor[:, 0] += 1e-3
    return {
        "v_template": rng.normal(size=(num_v, 3)) * 0.05,
        "shapedirs": rng.normal(size=(num_v, 3, 10)) * 0.01,
        "posedirs": rng.normal(size=(num_v, 3, 135)) * 0.01,
        "J_regressor": regressor / regressor.sum(axis=1, keepdims=True),
        "weights": weights / weights.sum(axis=1, keepdims=True),
    }


def _tiny_model(num_v: int = 12, seed: int = 0) -> HandModel:
    arrays = _random_model_arrays(num_v, seed)
    return HandModel(
        faces=np.array([[0, 1, 2]]),
        parents=np.array(PARENTS),
        side="right",
        kind="test",
        hands_components=np.eye(45),
        hands_mean=np.zeros(45),
        dtype=torch.float64,
        **arrays,
    )


def _lbs_loop_reference(arrays, betas, full_pose):
    """Per-sample, per-joint, per-vertex loops with scipy rotations (float64)."""
    out_v, out_j = [], []
    for b in range(betas.shape[0]):
        shaped = arrays["v_template"] + arrays["shapedirs"] @ betas[b]
        joints = arrays["J_regressor"] @ shaped
        rots = Rotation.from_rotvec(full_pose[b]).as_matrix()
        feature = np.concatenate([(rots[k] - np.eye(3)).ravel() for k in range(1, 16)])
        posed = shaped + arrays["posedirs"] @ feature
        world = []
        for k in range(16):
            local = np.eye(4)
            local[:3, :3] = rots[k]
            local[:3, 3] = joints[k] - (joints[PARENTS[k]] if k else 0.0)
            world.append(local if k == 0 else world[PARENTS[k]] @ local)
        skinned = np.zeros_like(posed)
        for v in range(len(posed)):
            for k in range(16):
                rest_removed = world[k] @ np.append(posed[v] - joints[k], 1.0)
                skinned[v] += arrays["weights"][v, k] * rest_removed[:3]
        out_v.append(skinned)
        out_j.append(np.array([w[:3, 3] for w in world]))
    return np.array(out_v), np.array(out_j)


def test_rodrigues_matches_scipy_over_angle_range():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-7, 1e-4, 9.9e-4, 1.01e-3], rng.uniform(0, np.pi, 33), [np.pi]])
    vecs = axes * angles[:, None]
    got = batch_rodrigues(torch.as_tensor(vecs)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(vecs).as_matrix(), rtol=0, atol=1e-13)


def test_rodrigues_float32_is_accurate_near_zero():
    vecs = torch.tensor([[1e-6, 0.0, 0.0], [0.0, 3e-4, 1e-4]], dtype=torch.float32)
    expected = Rotation.from_rotvec(vecs.double().numpy()).as_matrix()
    np.testing.assert_allclose(batch_rodrigues(vecs).double().numpy(), expected, rtol=0, atol=1e-7)


def test_rodrigues_gradient_at_zero_is_the_generator():
    zero = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda r: batch_rodrigues(r)[0], zero)  # [3, 3, 1, 3]
    for axis in range(3):
        generator = np.cross(np.eye(3)[axis], np.eye(3))  # column k: e_axis x e_k
        np.testing.assert_allclose(jac[:, :, 0, axis].numpy(), generator.T, atol=1e-12)


@pytest.mark.parametrize("scale", [5e-4, 0.7, 3.0])
def test_rodrigues_gradcheck(scale):
    gen = torch.Generator().manual_seed(2)
    vecs = (scale * torch.randn(4, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(batch_rodrigues, (vecs,))


def test_lbs_matches_loop_reference():
    arrays = _random_model_arrays(9, seed=3)
    rng = np.random.default_rng(4)
    betas = rng.normal(size=(3, 10))
    full_pose = rng.normal(size=(3, 16, 3)) * 0.8
    full_pose[1] = 0.0  # rest pose in the batch
    vertices, joints = lbs(
        torch.as_tensor(betas),
        torch.as_tensor(full_pose),
        *(torch.as_tensor(arrays[k]) for k in ("v_template", "shapedirs", "posedirs", "J_regressor")),
        PARENTS,
        torch.as_tensor(arrays["weights"]),
    )
    ref_v, ref_j = _lbs_loop_reference(arrays, betas, full_pose)
    # float64 throughout; only summation order differs.
    np.testing.assert_allclose(vertices.numpy(), ref_v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(joints.numpy(), ref_j, rtol=0, atol=1e-12)


def test_lbs_matches_smplx():
    smplx_lbs = pytest.importorskip("smplx.lbs")
    arrays = _random_model_arrays(50, seed=5)
    gen = torch.Generator().manual_seed(6)
    betas = torch.randn(5, 10, generator=gen, dtype=torch.float64)
    full_pose = 0.7 * torch.randn(5, 48, generator=gen, dtype=torch.float64)
    t = {k: torch.as_tensor(v) for k, v in arrays.items()}
    ours_v, ours_j = lbs(betas, full_pose.view(5, 16, 3), t["v_template"], t["shapedirs"], t["posedirs"],
                         t["J_regressor"], PARENTS, t["weights"])
    # smplx keeps posedirs as [135, V*3] and parents as a tensor.
    posedirs = t["posedirs"].reshape(-1, 135).T
    ref_v, ref_j = smplx_lbs.lbs(betas, full_pose, t["v_template"], t["shapedirs"], posedirs,
                                 t["J_regressor"], torch.as_tensor(PARENTS), t["weights"])
    # smplx's Rodrigues adds 1e-8 to every angle, a relative error of ~1e-8.
    torch.testing.assert_close(ours_v, ref_v, rtol=0, atol=1e-7)
    torch.testing.assert_close(ours_j, ref_j, rtol=0, atol=1e-7)


def test_hand_model_gradcheck_including_zero_angles():
    model = _tiny_model()
    gen = torch.Generator().manual_seed(7)
    orient = (0.5 * torch.randn(2, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    pose = 0.5 * torch.randn(2, 45, generator=gen, dtype=torch.float64)
    pose[0, :9] = 0.0  # exact zero rotations: the gradient there must be finite and right
    pose.requires_grad_()
    betas = torch.randn(2, 10, generator=gen, dtype=torch.float64).requires_grad_()
    transl = torch.randn(2, 3, generator=gen, dtype=torch.float64).requires_grad_()

    def fn(o, p, b, t):
        out = model(o, p, b, t)
        return out.vertices, out.joints

    assert torch.autograd.gradcheck(fn, (orient, pose, betas, transl))


def test_global_rotation_pivots_about_the_wrist_joint():
    model = _tiny_model(num_v=20, seed=8)
    gen = torch.Generator().manual_seed(9)
    betas = torch.randn(1, 10, generator=gen, dtype=torch.float64)
    orient = torch.tensor([[0.3, -1.1, 0.6]], dtype=torch.float64)
    transl = torch.tensor([[0.1, 0.2, -0.3]], dtype=torch.float64)
    out = model(orient, torch.zeros(1, 45, dtype=torch.float64), betas, transl)
    rest = model(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 45, dtype=torch.float64), betas)
    rot = torch.as_tensor(Rotation.from_rotvec(orient[0].numpy()).as_matrix())
    wrist = rest.joints[0, 0]
    expected = (rest.vertices[0] - wrist) @ rot.T + wrist + transl[0]
    torch.testing.assert_close(out.vertices[0], expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.joints[0, 0], wrist + transl[0], rtol=0, atol=1e-12)


def test_pca_and_mean_pose_options():
    base = _tiny_model(num_v=10, seed=10)
    rng = np.random.default_rng(11)
    components = np.linalg.qr(rng.normal(size=(45, 45)))[0].T
    mean = rng.normal(size=45) * 0.2
    kwargs = {k: getattr(base, k).numpy() for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights")}
    pca = HandModel(faces=np.array([[0, 1, 2]]), parents=np.array(PARENTS), side="right", kind="test",
                    hands_components=components, hands_mean=mean, use_pca=True, num_pca_comps=5,
                    flat_hand_mean=False, dtype=torch.float64, **kwargs)
    coeffs = torch.as_tensor(rng.normal(size=(2, 5)))
    full = torch.as_tensor(coeffs.numpy() @ components[:5] + mean)
    zeros = torch.zeros(2, 3, dtype=torch.float64)
    torch.testing.assert_close(pca(zeros, coeffs).vertices, base(zeros, full).vertices, rtol=0, atol=1e-12)
    with pytest.raises(HandModelError, match=r"hand_pose has shape \[2, 45\], expected \[2, 5\]"):
        pca(zeros, full)
    with pytest.raises(HandModelError, match="num_pca_comps=46 is outside 1..45"):
        HandModel(faces=np.array([[0, 1, 2]]), parents=np.array(PARENTS), side="right", kind="test",
                  hands_components=components, hands_mean=mean, use_pca=True, num_pca_comps=46, **kwargs)


def test_model_rejects_bad_arrays():
    base = _tiny_model(num_v=10, seed=12)
    kwargs = {k: getattr(base, k).numpy() for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights")}
    common = dict(parents=np.array(PARENTS), side="right", kind="test", hands_components=np.eye(45),
                  hands_mean=np.zeros(45), source="unit-test")
    with pytest.raises(HandModelError, match=r"unit-test: weights has shape \(10, 15\), expected \(10, 16\)"):
        HandModel(faces=np.array([[0, 1, 2]]), **{**kwargs, "weights": kwargs["weights"][:, :15]}, **common)
    with pytest.raises(HandModelError, match="unit-test: faces index vertices 0..10, the model has 10"):
        HandModel(faces=np.array([[0, 1, 10]]), **kwargs, **common)
    bad_tree = np.array(PARENTS)
    bad_tree[5] = 0
    with pytest.raises(HandModelError, match="kinematic tree .* is not MANO's"):
        HandModel(faces=np.array([[0, 1, 2]]), **kwargs, **{**common, "parents": bad_tree})
