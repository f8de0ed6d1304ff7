from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from dytact_core.errors import ConfigError
from dytact_core.surfels import (
    BindingStrategy,
    ContactGuidedStrategy,
    DefaultStrategy,
    HandSurfels,
    contact_voxel_mask,
    duplicate,
    face_frames,
    keep_last_per_face,
    quat_to_matrix,
    remove,
    reset_opacity,
    restore_params,
    slice_info,
    split,
)

TRAINABLE = ("means", "quats", "scales", "opacities", "colors")


def _group(n: int = 12, faces: int = 4, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    params = nn.ParameterDict(
        {
            "means": nn.Parameter(torch.randn(n, 3, generator=gen)),
            "quats": nn.Parameter(torch.randn(n, 4, generator=gen)),
            "scales": nn.Parameter(torch.randn(n, 2, generator=gen) - 3.0),
            "opacities": nn.Parameter(torch.randn(n, generator=gen)),
            "colors": nn.Parameter(torch.randn(n, 3, generator=gen)),
            "face_ids": nn.Parameter(torch.arange(n) % faces, requires_grad=False),
        }
    )
    optimizers = {k: torch.optim.Adam([params[k]], lr=1e-3) for k in TRAINABLE}
    # Two real Adam steps so every moment buffer holds distinct non-zero values.
    for _ in range(2):
        loss = sum((params[k] * torch.randn(params[k].shape, generator=gen)).sum() for k in TRAINABLE)
        loss.backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad()
    return params, optimizers


def _snapshot(params, optimizers):
    values = {k: p.detach().clone() for k, p in params.items()}
    moments = {
        k: {m: optimizers[k].state[params[k]][m].clone() for m in ("exp_avg", "exp_avg_sq")} for k in TRAINABLE
    }
    return values, moments


def _check_aligned(params, optimizers):
    """Optimizer holds the current tensors, moments have their shapes, Adam can still step."""
    n = params["means"].shape[0]
    for k, p in params.items():
        assert p.shape[0] == n, k
        if k in optimizers:
            group = optimizers[k].param_groups[0]["params"]
            assert len(group) == 1 and group[0] is p
            st = optimizers[k].state[p]
            assert not st or st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
    loss = sum(params[k].square().sum() for k in TRAINABLE)
    loss.backward()
    for opt in optimizers.values():
        opt.step()
        opt.zero_grad()


def test_duplicate_keeps_moments_and_zeroes_new_rows():
    params, optimizers = _group()
    values, moments = _snapshot(params, optimizers)
    state = {"grad2d": torch.arange(12.0), "count": torch.ones(12)}
    mask = torch.zeros(12, dtype=torch.bool)
    mask[[1, 5, 7]] = True
    assert duplicate(params, optimizers, state, mask) == 3
    assert params["means"].shape == (15, 3)
    for k in params:
        torch.testing.assert_close(params[k][:12], values[k])
        torch.testing.assert_close(params[k][12:], values[k][[1, 5, 7]])
    for k in TRAINABLE:
        for m in ("exp_avg", "exp_avg_sq"):
            v = optimizers[k].state[params[k]][m]
            torch.testing.assert_close(v[:12], moments[k][m])
            assert torch.count_nonzero(v[12:]) == 0
    torch.testing.assert_close(state["grad2d"], torch.cat([torch.arange(12.0), torch.zeros(3)]))
    assert not params["face_ids"].requires_grad and params["face_ids"].dtype == torch.long
    _check_aligned(params, optimizers)


def test_split_children_in_tangent_plane_with_parent_face():
    torch.manual_seed(0)
    params, optimizers = _group()
    values, moments = _snapshot(params, optimizers)
    state = {"grad2d": torch.arange(12.0), "count": torch.ones(12)}
    mask = torch.zeros(12, dtype=torch.bool)
    mask[[2, 9]] = True
    rest = [i for i in range(12) if i not in (2, 9)]
    assert split(params, optimizers, state, mask) == 2
    assert params["means"].shape == (14, 3)
    for k in params:
        torch.testing.assert_close(params[k][:10], values[k][rest])
    # Children order: [first sample of each parent, second sample of each parent].
    parents = torch.tensor([2, 9, 2, 9])
    assert torch.equal(params["face_ids"][10:], values["face_ids"][parents])
    torch.testing.assert_close(params["scales"][10:], values["scales"][parents] - math.log(1.6))
    torch.testing.assert_close(params["quats"][10:], values["quats"][parents])
    torch.testing.assert_close(params["opacities"][10:], values["opacities"][parents])
    normals = quat_to_matrix(values["quats"][parents])[:, :, 2]
    offsets = params["means"][10:] - values["means"][parents]
    torch.testing.assert_close((offsets * normals).sum(-1), torch.zeros(4), atol=1e-6, rtol=0)
    assert torch.all(offsets.norm(dim=-1) > 0)
    for k in TRAINABLE:
        for m in ("exp_avg", "exp_avg_sq"):
            v = optimizers[k].state[params[k]][m]
            torch.testing.assert_close(v[:10], moments[k][m][rest])
            assert torch.count_nonzero(v[10:]) == 0
    torch.testing.assert_close(state["grad2d"], torch.cat([torch.arange(12.0)[rest], torch.zeros(4)]))
    _check_aligned(params, optimizers)


def test_remove_and_reset_opacity():
    params, optimizers = _group()
    values, moments = _snapshot(params, optimizers)
    state = {"grad2d": torch.arange(12.0), "count": torch.ones(12)}
    mask = torch.zeros(12, dtype=torch.bool)
    mask[[0, 11]] = True
    assert remove(params, optimizers, state, mask) == 2
    for k in params:
        torch.testing.assert_close(params[k], values[k][1:11])
    for k in TRAINABLE:
        torch.testing.assert_close(optimizers[k].state[params[k]]["exp_avg"], moments[k]["exp_avg"][1:11])
    reset_opacity(params, optimizers, 0.01)
    expected = torch.minimum(values["opacities"][1:11], torch.tensor(math.log(0.01 / 0.99)))
    torch.testing.assert_close(params["opacities"], expected)
    assert torch.count_nonzero(optimizers["opacities"].state[params["opacities"]]["exp_avg"]) == 0
    torch.testing.assert_close(optimizers["means"].state[params["means"]]["exp_avg"], moments["means"]["exp_avg"][1:11])
    _check_aligned(params, optimizers)


def _info(grad_norms: torch.Tensor, cameras: int = 1, width: int = 100, height: int = 100) -> dict:
    """Synthetic rasterizer info whose normalised per-surfel gradient norm is `grad_norms`."""
    n = grad_norms.shape[0]
    grad = torch.zeros(cameras, n, 2)
    # Undo the (width / 2 * C) normalisation the strategy applies.
    grad[..., 0] = grad_norms / (width / 2.0 * cameras)
    return {"means2d_grad": grad, "radii": torch.ones(cameras, n, dtype=torch.int32), "width": width, "height": height}


def test_default_strategy_clone_split_prune_by_hand():
    params, optimizers = _group(6)
    with torch.no_grad():
        params["scales"][:] = math.log(0.001)
        params["scales"][1] = math.log(0.05)  # big: splits
        params["opacities"][:] = 0.0
        params["opacities"][4] = -8.0  # sigmoid ~ 3e-4 < 0.005: pruned
    strategy = DefaultStrategy(refine_start_iter=0, refine_every=10, reset_every=1000)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    grads = torch.tensor([3e-4, 3e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    for step in range(1, 10):
        assert strategy.step_post_backward(params, optimizers, state, step, _info(grads)) == {
            "cloned": 0, "split": 0, "pruned": 0,
        }
    counts = strategy.step_post_backward(params, optimizers, state, 10, _info(grads))
    assert counts == {"cloned": 1, "split": 1, "pruned": 1}
    # 6 + 1 clone - 1 split parent + 2 children - 1 pruned = 7.
    assert params["means"].shape[0] == 7
    assert torch.count_nonzero(state["grad2d"]) == 0 and state["grad2d"].shape == (7,)
    _check_aligned(params, optimizers)


def test_gradient_accumulates_only_where_visible_and_uses_means2d_grad():
    params, optimizers = _group(3)
    strategy = DefaultStrategy(refine_start_iter=100)
    state = strategy.initialize_state()
    means2d = torch.zeros(2, 3, 2, requires_grad=True)
    (means2d * torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]])).sum().backward()
    info = {"means2d": means2d, "radii": torch.tensor([[1, 0, 1], [1, 1, 0]]), "width": 10, "height": 20}
    strategy.step_post_backward(params, optimizers, state, 1, info)
    # Camera 0 grad (1, 0) * 10/2 * 2; camera 1 grad (0, 2) * 20/2 * 2.
    torch.testing.assert_close(state["grad2d"], torch.tensor([10.0 + 40.0, 40.0, 10.0]))
    torch.testing.assert_close(state["count"], torch.tensor([2.0, 1.0, 1.0]))


def test_disabled_strategy_does_nothing():
    params, optimizers = _group(6)
    values, _ = _snapshot(params, optimizers)
    strategy = DefaultStrategy(enabled=False, refine_start_iter=0, refine_every=1, reset_every=1)
    state = strategy.initialize_state()
    for step in range(1, 5):
        strategy.step_post_backward(params, optimizers, state, step, _info(torch.ones(6)))
    for k in params:
        torch.testing.assert_close(params[k], values[k])


def test_opacity_reset_on_schedule():
    params, optimizers = _group(6)
    with torch.no_grad():
        params["opacities"][:] = 3.0
    strategy = DefaultStrategy(refine_start_iter=10_000, reset_every=5)
    state = strategy.initialize_state()
    strategy.step_post_backward(params, optimizers, state, 4, _info(torch.zeros(6)))
    assert torch.all(params["opacities"] == 3.0)
    strategy.step_post_backward(params, optimizers, state, 5, _info(torch.zeros(6)))
    torch.testing.assert_close(torch.sigmoid(params["opacities"]), torch.full((6,), 0.01))


def test_keep_last_per_face_by_hand():
    face_ids = torch.tensor([0, 0, 0, 1, 1, 2])
    score = torch.tensor([0.1, 0.5, 0.5, 0.2, 0.3, 0.0])
    prune = torch.tensor([True, True, True, True, False, True])
    # Face 0 all pruned: keep the first of the tied maxima (index 1). Face 1 keeps 4. Face 2 keeps 5.
    out = keep_last_per_face(prune, face_ids, score)
    assert out.tolist() == [True, False, True, True, False, False]


def test_binding_strategy_never_empties_a_face():
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    verts = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]])
    hand = HandSurfels(faces, 4, per_face=3, generator=torch.Generator().manual_seed(0))
    params = hand.params
    optimizers = {k: torch.optim.Adam([params[k]], lr=1e-3) for k in TRAINABLE}
    gen = torch.Generator().manual_seed(1)
    strategy = BindingStrategy(refine_start_iter=0, refine_every=1, reset_every=10_000, grow_scale3d=0.5)
    state = strategy.initialize_state(scene_scale=0.01)
    face_scales = face_frames(verts, faces)[2]  # [F], about 0.01 m
    emptied = 0
    for step in range(1, 30):
        n = hand.num_surfels
        with torch.no_grad():
            # Most surfels transparent, so pruning would empty faces without the rule.
            params["opacities"][:] = torch.where(torch.rand(n, generator=gen) < 0.8, -10.0, 0.0)
        opaque = torch.zeros(4).index_add_(0, params["face_ids"], (params["opacities"] == 0).float())
        emptied += int((opaque == 0).any())
        before_faces = params["face_ids"].clone()
        info = _info(torch.rand(n, generator=gen) * 6e-4)
        info["face_scales"] = face_scales
        strategy.step_post_backward(params, optimizers, state, step, info)
        assert set(params["face_ids"].tolist()) == {0, 1, 2, 3}
        assert set(params["face_ids"].tolist()) <= set(before_faces.tolist())
        _check_aligned(params, optimizers)
    assert emptied > 5  # the rule was needed many times


def test_binding_split_children_keep_face_ids():
    hand = HandSurfels(torch.tensor([[0, 1, 2], [0, 2, 1]]), 3, per_face=2, generator=torch.Generator().manual_seed(0))
    params = hand.params
    optimizers = {k: torch.optim.Adam([params[k]], lr=1e-3) for k in TRAINABLE}
    with torch.no_grad():
        params["opacities"][:] = 0.0
    strategy = BindingStrategy(refine_start_iter=0, refine_every=1, reset_every=10_000)
    state = strategy.initialize_state(scene_scale=1.0)
    info = _info(torch.tensor([1e-3, 0.0, 0.0, 1e-3]))
    # k = 1 m with exp(s) = 0.5: world scale 0.5 > 0.01 -> split surfels 0 (face 0) and 3 (face 1).
    info["face_scales"] = torch.ones(2)
    counts = strategy.step_post_backward(params, optimizers, state, 1, info)
    assert counts["split"] == 2 and counts["cloned"] == 0
    assert params["face_ids"].tolist() == [0, 1, 0, 1, 0, 1]


def test_binding_strategy_needs_face_scales():
    hand = HandSurfels(torch.tensor([[0, 1, 2]]), 3, per_face=2)
    optimizers = {k: torch.optim.Adam([hand.params[k]]) for k in TRAINABLE}
    strategy = BindingStrategy(refine_start_iter=0, refine_every=1)
    with pytest.raises(ConfigError, match="face_scales"):
        strategy.step_post_backward(hand.params, optimizers, strategy.initialize_state(), 1, _info(torch.ones(2)))


def _voxel_mask_reference(hand, obj, size):
    key = lambda p: tuple(math.floor(float(c) / size) for c in p)  # noqa: E731
    hand_keys, obj_keys = {key(p) for p in hand}, {key(p) for p in obj}
    both = hand_keys & obj_keys
    return [key(p) in both for p in hand], [key(p) in both for p in obj]


def test_contact_voxels_by_hand():
    tau = 0.004
    size = tau / math.sqrt(3)  # 2.309 mm
    hand = torch.tensor([[0.0005, 0.0005, 0.0005], [0.0100, 0.0, 0.0], [-0.0005, 0.0005, 0.0005]])
    obj = torch.tensor([[0.0020, 0.0020, 0.0020], [0.0030, 0.0, 0.0], [-0.0001, 0.001, 0.001]])
    hm, om = contact_voxel_mask(hand, obj, size)
    # Voxel (0,0,0) holds hand 0 and object 0; voxel (-1,0,0) holds hand 2 and object 2;
    # hand 1 (voxel (4,0,0)) and object 1 (voxel (1,0,0)) are alone.
    assert hm.tolist() == [True, False, True]
    assert om.tolist() == [True, False, True]


def test_contact_voxels_match_reference_on_random_points():
    gen = torch.Generator().manual_seed(0)
    hand = torch.rand(300, 3, generator=gen, dtype=torch.float64) * 0.03
    obj = torch.rand(300, 3, generator=gen, dtype=torch.float64) * 0.03 + 0.01
    size = 0.004 / math.sqrt(3)
    hm, om = contact_voxel_mask(hand, obj, size)
    ref_h, ref_o = _voxel_mask_reference(hand, obj, size)
    assert hm.tolist() == ref_h and om.tolist() == ref_o
    assert 0 < sum(ref_h) < 300  # the case exercises both outcomes


def test_contact_guided_masks_groups_and_threshold():
    strategy = ContactGuidedStrategy(base=DefaultStrategy(refine_start_iter=0, refine_every=1), grad_factor=0.5)
    left = torch.tensor([[0.0005, 0.0005, 0.0005]])
    right = torch.tensor([[0.05, 0.05, 0.05], [0.1, 0.1, 0.1]])
    obj_a = torch.tensor([[0.0006, 0.0006, 0.0006]])
    obj_b = torch.tensor([[0.1001, 0.1001, 0.1001]])
    hands, objects = strategy.contact_masks([left, right], [obj_a, obj_b])
    assert [m.tolist() for m in hands] == [[True], [False, True]]
    assert [m.tolist() for m in objects] == [[True], [True]]
    off = ContactGuidedStrategy(enabled=False)
    hands, objects = off.contact_masks([left, right], [obj_a, obj_b])
    assert not any(m.any() for m in hands + objects)

    # Mean gradient 1.5e-4 sits between 0.5 * 2e-4 and 2e-4: only the masked surfel grows.
    params, optimizers = _group(4)
    with torch.no_grad():
        params["scales"][:] = math.log(0.001)
        params["opacities"][:] = 0.0
    state = strategy.initialize_state()
    mask = torch.tensor([True, False, False, False])
    counts = strategy.step_post_backward(params, optimizers, state, 1, _info(torch.full((4,), 1.5e-4)), mask)
    assert counts["cloned"] == 1
    torch.testing.assert_close(params["means"][4], params["means"][0])
    off = ContactGuidedStrategy(base=DefaultStrategy(refine_start_iter=0, refine_every=1), enabled=False)
    counts = off.step_post_backward(params, optimizers, off.initialize_state(), 1, _info(torch.full((5,), 1.5e-4)),
                                    torch.ones(5, dtype=torch.bool))
    assert counts["cloned"] == 0


def test_slice_info_reads_grad_of_joint_render():
    means2d = torch.zeros(2, 5, 2, requires_grad=True)
    (means2d * torch.arange(20.0).reshape(2, 5, 2)).sum().backward()
    info = {"means2d": means2d, "radii": torch.arange(10).reshape(2, 5), "width": 8, "height": 6}
    part = slice_info(info, 1, 3)
    torch.testing.assert_close(part["means2d_grad"], torch.arange(20.0).reshape(2, 5, 2)[:, 1:3])
    assert part["radii"].tolist() == [[1, 2], [6, 7]] and part["n_cameras"] == 2 and part["width"] == 8


def test_strategy_errors():
    params, optimizers = _group(3)
    with pytest.raises(ConfigError, match=r"params\['colors'\] has no optimizer"):
        DefaultStrategy().check_sanity(params, {k: v for k, v in optimizers.items() if k != "colors"})
    with pytest.raises(ConfigError, match="requires grad but has no optimizer"):
        duplicate(params, {k: v for k, v in optimizers.items() if k != "colors"}, {}, torch.ones(3, dtype=torch.bool))
    params, optimizers = _group(3)
    with pytest.raises(ConfigError, match="grad is None"):
        DefaultStrategy().step_post_backward(
            params, optimizers, {"grad2d": None}, 1,
            {"means2d": torch.zeros(1, 3, 2), "radii": torch.ones(1, 3), "width": 1, "height": 1},
        )
    with pytest.raises(ConfigError, match="neither 'means2d'"):
        DefaultStrategy().step_post_backward(params, optimizers, {"grad2d": None}, 1, {"radii": torch.ones(1, 3)})
    with pytest.raises(ConfigError, match=r"expected means2d grad \[C, 3, 2\]"):
        DefaultStrategy().step_post_backward(params, optimizers, {}, 1, _info(torch.ones(4)))
    with pytest.raises(ConfigError, match="reset_opacity"):
        DefaultStrategy(reset_opacity=0.0)
    with pytest.raises(ConfigError, match="refine_every"):
        DefaultStrategy(refine_every=0)
    with pytest.raises(ConfigError, match="tau"):
        ContactGuidedStrategy(tau=0.0)
    with pytest.raises(ConfigError, match="voxel_size"):
        contact_voxel_mask(torch.zeros(1, 3), torch.zeros(1, 3), 0.0)
    with pytest.raises(ConfigError, match="span voxel indices beyond"):
        contact_voxel_mask(torch.tensor([[1e4, 0.0, 0.0]]), torch.zeros(1, 3), 0.001)
    with pytest.raises(ConfigError, match=r"contact_mask must be \[3\]"):
        ContactGuidedStrategy().step_post_backward(params, optimizers, {}, 1, _info(torch.ones(3)),
                                                   torch.ones(2, dtype=torch.bool))
    shared = torch.optim.Adam([params["means"], params["quats"]])
    with pytest.raises(ConfigError, match="one parameter per optimizer"):
        remove(params, {**optimizers, "means": shared}, {}, torch.zeros(3, dtype=torch.bool))


def _train(params, optimizers, strategy, state, steps):
    for step in steps:
        gen = torch.Generator().manual_seed(step)
        n = params["means"].shape[0]
        loss = sum((params[k] * torch.randn(params[k].shape, generator=gen)).sum() for k in TRAINABLE)
        loss.backward()
        info = _info(torch.rand(n, generator=gen) * 4e-4)
        info["face_scales"] = torch.full((4,), 0.05)
        strategy.step_post_backward(params, optimizers, state, step, info)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)


def test_checkpoint_resume_continues_exactly():
    import copy

    strategy = BindingStrategy(refine_start_iter=0, refine_every=3, reset_every=7)
    torch.manual_seed(5)
    params, optimizers = _group(12)
    # Scene scale 0.1: world scales around 2.5 mm exceed 0.01 x 0.1, so growth splits (and uses the RNG).
    state = strategy.initialize_state(scene_scale=0.1)
    _train(params, optimizers, strategy, state, range(1, 11))
    checkpoint = copy.deepcopy(
        {
            "params": {k: p.detach() for k, p in params.items()},
            "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
            "strategy": state,
            "rng": torch.get_rng_state(),
        }
    )
    _train(params, optimizers, strategy, state, range(11, 21))

    fresh, _ = _group(5, seed=9)
    restore_params(fresh, checkpoint["params"])
    fresh_opts = {k: torch.optim.Adam([fresh[k]], lr=1e-3) for k in TRAINABLE}
    for k, opt in fresh_opts.items():
        opt.load_state_dict(checkpoint["optimizers"][k])
    fresh_state = checkpoint["strategy"]
    torch.set_rng_state(checkpoint["rng"])
    _train(fresh, fresh_opts, strategy, fresh_state, range(11, 21))
    assert params["means"].shape[0] != 12  # density control changed N along the way
    for k in params:
        assert torch.equal(fresh[k], params[k]), k
    for k in TRAINABLE:
        assert torch.equal(fresh_opts[k].state[fresh[k]]["exp_avg_sq"], optimizers[k].state[params[k]]["exp_avg_sq"])
    assert torch.equal(fresh_state["grad2d"], state["grad2d"])


def test_restore_params_errors():
    params, _ = _group(3)
    with pytest.raises(ConfigError, match=r"lacks parameter\(s\) \['face_ids'\]"):
        restore_params(params, {k: params[k] for k in TRAINABLE})
    bad = {k: p.detach() for k, p in params.items()}
    bad["means"] = torch.zeros(3, 2)
    with pytest.raises(ConfigError, match="'means' has shape"):
        restore_params(params, bad)


def test_more_strategy_errors():
    params, optimizers = _group(3)
    with pytest.raises(ConfigError, match="does not hold that parameter"):
        other = torch.optim.Adam([nn.Parameter(torch.zeros(3, 3))])
        remove(params, {**optimizers, "means": other}, {}, torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ConfigError, match="split_scale_factor"):
        DefaultStrategy(split_scale_factor=0.0)
    with pytest.raises(ConfigError, match="grad_factor"):
        ContactGuidedStrategy(grad_factor=0.0)
    params, optimizers = _group(3)
    without_quats = {k: v for k, v in params.items() if k != "quats"}
    with pytest.raises(ConfigError, match="params lack 'quats'"):
        DefaultStrategy().check_sanity(without_quats, optimizers)
    uneven = dict(params)
    uneven["colors"] = nn.Parameter(torch.zeros(4, 3))
    with pytest.raises(ConfigError, match=r"params\['colors'\] has 4 rows, means has 3"):
        DefaultStrategy().check_sanity(uneven, optimizers)
    without_faces = {k: v for k, v in params.items() if k != "face_ids"}
    with pytest.raises(ConfigError, match="params lack 'face_ids'"):
        BindingStrategy().check_sanity(without_faces, optimizers)
    with pytest.raises(ConfigError, match=r"hand_means must be \[N, 3\]"):
        contact_voxel_mask(torch.zeros(2, 2), torch.zeros(1, 3), 0.1)
    info = _info(torch.ones(3))
    info["grad_threshold_scale"] = torch.ones(2)
    with pytest.raises(ConfigError, match=r"grad_threshold_scale must be \[3\]"):
        DefaultStrategy(refine_start_iter=0, refine_every=1).step_post_backward(params, optimizers, {}, 1, info)
