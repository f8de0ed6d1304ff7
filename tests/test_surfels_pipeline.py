"""The surfel pieces assembled as the window fitter will use them, with a stand-in for the rasterizer.

The stand-in projects surfel centres to pixels (the tensor whose gradient
the strategies read as `means2d`), so the strategies, losses, refinement and
contacts run together without the real rasterizer.
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh

from dytact_core.cameras import dome_rig
from dytact_core.contact import ContactAccumulator, instant_contacts
from dytact_core.losses import LossWeights, combine_losses, isotropy_loss, position_regularizer, scale_regularizer
from dytact_core.surfels import (
    BindingStrategy,
    ContactGuidedStrategy,
    DefaultStrategy,
    HandSurfels,
    ObjectSurfels,
    RefinementMLP,
    face_frames,
    slice_info,
    surfel_normals,
)

TRAINABLE = ("means", "quats", "scales", "opacities", "colors")


def _project(means: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor) -> torch.Tensor:  # -> [C, N, 2]
    cam = torch.einsum("cij,nj->cni", viewmats[:, :3, :3], means) + viewmats[:, None, :3, 3]
    pix = torch.einsum("cij,cnj->cni", Ks, cam)
    return pix[..., :2] / pix[..., 2:3]


def test_hand_and_object_fit_steps_with_density_control():
    torch.manual_seed(0)
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    verts = torch.tensor(mesh.vertices, dtype=torch.float32)
    faces = torch.tensor(mesh.faces, dtype=torch.long)
    hand = HandSurfels(faces, len(verts), side="right")
    obj_pts = trimesh.sample.sample_surface_even(trimesh.creation.icosphere(radius=0.02), 200, seed=0)[0]
    obj = ObjectSurfels.from_points(obj_pts + np.array([0.0, 0.0, 0.0495]), num_frames=2)
    refine = RefinementMLP(num_frames=2, extent=0.1, config="cpu")
    cams = dome_rig(2, 0.4, width=64, height=64)
    viewmats = torch.tensor(np.stack([c.viewmat for c in cams]), dtype=torch.float32)
    Ks = torch.tensor(np.stack([c.K for c in cams]), dtype=torch.float32)

    groups = {"hand": hand.params, "object": obj.params}
    optimizers = {g: {k: torch.optim.Adam([p[k]], lr=1e-3) for k in TRAINABLE} for g, p in groups.items()}
    pose_opt = torch.optim.Adam([obj.pose_quats, obj.pose_trans], lr=1e-4)
    mlp_opt = torch.optim.Adam(refine.parameters(), lr=1e-4)
    contact_guided = ContactGuidedStrategy(
        base=BindingStrategy(refine_start_iter=0, refine_every=5, reset_every=1000, grow_grad2d=1e-4)
    )
    strategies = {"hand": contact_guided, "object": DefaultStrategy(refine_start_iter=0, refine_every=5, grow_grad2d=1e-4)}
    states = {g: s.initialize_state(scene_scale=0.1) for g, s in strategies.items()}
    weights = LossWeights()
    counts = {"hand": 0, "object": 0}
    losses = []
    for step in range(1, 11):
        frame = step % 2
        h_means, h_quats, h_scales = refine.refine(*hand.world(verts), frame)
        o_means, o_quats, o_scales = obj.world(frame)
        (hand_mask,), (obj_mask,) = contact_guided.contact_masks([h_means], [o_means])
        means = torch.cat([h_means, o_means])
        means2d = _project(means, viewmats, Ks)
        info = {"means2d": means2d, "radii": torch.ones(2, means.shape[0], dtype=torch.int32), "width": 64, "height": 64}
        for g in groups:
            strategies[g].step_pre_backward(groups[g], optimizers[g], states[g], step, info)
        # A stand-in image loss: pull the projected centres towards the image centre.
        image_term = ((means2d - 32.0) / 64.0).square().mean()
        terms = {
            "rgb": image_term,
            "position": position_regularizer(hand.params["means"]),
            "scale": scale_regularizer(hand.params["scales"]),
            "isotropy": isotropy_loss(torch.cat([h_scales, o_scales]), torch.cat([hand_mask, obj_mask])),
        }
        total, _ = combine_losses(terms, weights, step, 10)
        total.backward()
        losses.append(float(image_term.detach()))
        n_hand = h_means.shape[0]
        parts = {"hand": slice_info(info, 0, n_hand), "object": slice_info(info, n_hand, means.shape[0])}
        parts["hand"]["face_scales"] = face_frames(verts, faces)[2]
        out = contact_guided.step_post_backward(
            hand.params, optimizers["hand"], states["hand"], step, parts["hand"], contact_mask=hand_mask
        )
        counts["hand"] += out["cloned"] + out["split"]
        out = strategies["object"].step_post_backward(obj.params, optimizers["object"], states["object"], step,
                                                       parts["object"])
        counts["object"] += out["cloned"] + out["split"]
        for opts in [*optimizers.values(), {"pose": pose_opt, "mlp": mlp_opt}]:
            for opt in opts.values():
                opt.step()
                opt.zero_grad(set_to_none=True)

    assert counts["hand"] > 0 and counts["object"] > 0
    assert hand.num_surfels > 5 * len(faces) and obj.num_surfels > 200
    assert set(hand.params["face_ids"].tolist()) == set(range(len(faces)))
    for g, params in groups.items():
        for k in TRAINABLE:
            st = optimizers[g][k].state[params[k]]
            # The stand-in loss gives rotations, colours and opacities no gradient: Adam has no state for them.
            assert (not st and k in ("quats", "colors", "opacities")) or st["exp_avg"].shape == params[k].shape, (g, k)
    assert losses[-1] < losses[0]
    assert any(p.grad is None for p in refine.parameters())  # zero_grad ran; the MLP was in the graph
    assert refine.head.weight.abs().sum() > 0

    # Contacts of the fitted state: the sphere touches the hand sphere at its top.
    acc = ContactAccumulator(faces, len(verts), "right")
    with torch.no_grad():
        h_means, h_quats, _ = refine.refine(*hand.world(verts), 1)
        contact, values = instant_contacts(h_means, surfel_normals(h_quats), hand.params["face_ids"],
                                           obj.world(1)[0], "right", stamp_ns=1)
    acc.add(hand.params["face_ids"], values)
    res = acc.result()
    assert len(contact) > 0 and np.all(contact.positions[:, 2] > 0.02)
    top = int(np.argmax(mesh.vertices[:, 2]))
    assert res.per_vertex[top] > 0 and res.per_vertex[int(np.argmin(mesh.vertices[:, 2]))] == 0
