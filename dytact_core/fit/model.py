"""The DyTact scene model: hand surfel groups, the refinement MLP, object surfels.

One hand group per tracked side, bound to that side's hand mesh posed by the
tracked MANO parameters (fixed inputs, as in the paper, or with a learnable
per-frame correction of the pose and translation, `FitConfig.hand_pose_refine`,
posed through the hand model's LBS each time a frame is asked for); one refinement MLP
shared by both hands (its input includes the surfel position, so it tells
them apart); one object group per object with a learnable pose per frame.

The MLP's time input is the frame's position in the window being fitted
(j - window start, over the window length), not in the whole sequence: a
live stream has no known length, and a window's frames are final once it is
fitted, so the module only ever needs to tell the frames of one window
apart. The frame count can grow (`extend_frames`) as a stream delivers frames.
`scene(frame)` assembles every surfel of a frame in world space, in a fixed
group order, ready for one joint rasterization.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from dytact_core.capture import Capture
from dytact_core.errors import CaptureError, ConfigError
from dytact_core.fit.config import FitConfig
from dytact_core.hands import HandModel, load_hand_model
from dytact_core.surfels import HandSurfels, ObjectSurfels, RefinementMLP, face_frames, surfel_normals
from dytact_core.surfels.shading import Lighting, outward

SIDES = ("left", "right")


class Group(NamedTuple):
    """A slice [start, stop) of a frame's surfels that belongs to one group."""

    name: str  # "hand_left", "hand_right", "object0", ...
    kind: str  # "hand" or "object"
    start: int
    stop: int


class Scene(NamedTuple):
    """All surfels of one frame, in world space, groups concatenated in order.

    means [N, 3], quats [N, 4], scales [N, 2] (metres), opacities [N],
    colors [N, 3]; `groups` names the slices; `face_scales` maps each hand
    group to its faces' scale k [F] at this frame, `hand_vertices` to the
    posed mesh [V, 3] its surfels are bound to (with gradient to the pose
    correction).
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor
    groups: list[Group]
    face_scales: dict[str, Tensor]
    hand_vertices: dict[str, Tensor]

    def slice(self, name: str) -> slice:
        for g in self.groups:
            if g.name == name:
                return slice(g.start, g.stop)
        raise ConfigError(f"Scene: no group {name!r}; groups are {[g.name for g in self.groups]}")

    def normals(self) -> Tensor:  # [N, 3]
        return surfel_normals(self.quats)


def mano_tensor(mano) -> Tensor:  # [T, 3 + P + 10 + 3] float32
    """A sequence's MANO parameters as one row per frame: global_orient, hand_pose, betas, transl."""
    return torch.cat([torch.as_tensor(np.asarray(getattr(mano, k)), dtype=torch.float32)
                      for k in ("global_orient", "hand_pose", "betas", "transl")], dim=1)


def posed_vertices(model: HandModel, mano, where: str) -> Tensor:  # [T, V, 3]
    """The hand mesh at every frame's tracked MANO parameters (no gradient).

    Frames are posed one at a time, so a frame's mesh is bit-identical
    whether it arrives alone (a stream) or with the whole sequence.
    """
    verts = []
    with torch.no_grad():
        for j in range(mano.num_frames):
            out = model(*(torch.as_tensor(getattr(mano, k)[j:j + 1], dtype=torch.float32)
                          for k in ("global_orient", "hand_pose", "betas", "transl")))
            verts.append(out.vertices)
    verts = torch.cat(verts)
    if not torch.isfinite(verts).all():
        raise CaptureError(f"{where}: MANO parameters of hand {mano.side!r} give non-finite vertices")
    return verts


class DyTactModel(nn.Module):
    """Hands bound to their tracked meshes, a refinement MLP and rigid objects.

    Build with :meth:`from_capture`.
    """

    def __init__(
        self,
        hands: dict[str, HandSurfels],
        hand_models: dict[str, HandModel],
        vertices: dict[str, Tensor],  # side -> [T, V, 3]
        objects: list[ObjectSurfels],
        refine: RefinementMLP | None,
        source: str = "capture",
        mano: dict[str, Tensor] | None = None,  # side -> [T, 3 + P + 10 + 3] tracked parameters
        shape_refine: bool = False,
        shading: bool = False,
        num_cameras: int = 0,
    ) -> None:
        super().__init__()
        self.source = source
        self.window_start = 0
        self.hands = nn.ModuleDict(hands)
        self.hand_models = dict(hand_models)  # not trained, not saved: rebuilt from the config
        for side, v in vertices.items():
            self.register_buffer(f"vertices_{side}", v)
        # Per-frame corrections of the tracked pose: rotations (global_orient and
        # hand_pose, axis-angle added to the tracked values) and translation.
        self.pose_delta: nn.ParameterDict | None = None
        self.transl_delta: nn.ParameterDict | None = None
        if mano is not None:
            for side, m in mano.items():
                self.register_buffer(f"mano_{side}", m)
            self.pose_delta = nn.ParameterDict(
                {s: nn.Parameter(torch.zeros(m.shape[0], m.shape[1] - 13)) for s, m in mano.items()})
            self.transl_delta = nn.ParameterDict({s: nn.Parameter(torch.zeros(m.shape[0], 3)) for s, m in mano.items()})
        # One shape correction per hand for the whole sequence: a subject's shape
        # does not change, and a tracker's shape error is constant.
        self.shape_delta: nn.ParameterDict | None = None
        if mano is not None and shape_refine:
            self.shape_delta = nn.ParameterDict({s: nn.Parameter(torch.zeros(10)) for s in mano})
        self.objects = nn.ModuleList(objects)
        self.refine = refine
        self.lighting = Lighting() if shading else None
        # Per training camera, the log of a colour gain on its renders (FitConfig.camera_gains).
        # Estimated, not trained (fit.appearance.estimate_camera_gains); a parameter so checkpoints hold it.
        self.log_gains = nn.Parameter(torch.zeros(num_cameras, 3), requires_grad=False) if num_cameras else None

    @classmethod
    def from_capture(cls, capture: Capture, config: FitConfig) -> "DyTactModel":
        """Initialise every group from a capture (tracked MANO, object init cloud)."""
        if not capture.hands:
            raise CaptureError(f"{capture.source}: field 'hands' is empty; DyTact needs at least one tracked hand")
        gen = torch.Generator().manual_seed(config.seed)
        T = capture.num_frames
        hands, models, verts, mano = {}, {}, {}, {}
        for side in SIDES:
            if side not in capture.hands:
                continue
            model = load_hand_model(side=side, kind=config.hand_model, mano_dir=config.mano_dir)
            v = posed_vertices(model, capture.hands[side], capture.source)
            if v.shape[0] != T:
                raise CaptureError(
                    f"{capture.source}: hand {side!r} has {v.shape[0]} frames of MANO parameters, capture has {T}"
                )
            hands[side] = HandSurfels(
                model.faces, v.shape[1], per_face=config.surfels_per_face,
                position_var=config.position_var, init_opacity=config.hand_opacity_init, side=side,
                generator=gen,
            )
            models[side], verts[side] = model, v
            mano[side] = mano_tensor(capture.hands[side])
        points = np.asarray(capture.object_points, dtype=np.float64)
        colors = capture.object_colors
        if config.object_surfels and points.shape[0] > config.object_surfels:
            keep = np.sort(np.random.default_rng(config.seed).choice(points.shape[0], config.object_surfels, replace=False))
            points = points[keep]
            colors = None if colors is None else np.asarray(colors)[keep]
        # The init cloud is in world coordinates at the first frame, so the
        # canonical frame is the world and every pose starts at the identity.
        objects = [ObjectSurfels.from_points(points, colors, num_frames=T, name="object0",
                                             init_opacity=config.object_opacity_init)]
        refine = None
        if config.use_refine:
            # Normalise by the first window only: a stream knows nothing later.
            all_v = torch.cat([v[: config.window or T].reshape(-1, 3) for v in verts.values()])
            lo, hi = all_v.min(0).values, all_v.max(0).values
            refine = RefinementMLP(
                num_frames=config.window or T, center=(lo + hi) / 2, extent=float((hi - lo).max() / 2) + 1e-3,
                config=config.refine,
            )
        model = cls(hands, models, verts, objects, refine, source=capture.source,
                    mano=mano if config.hand_pose_refine else None,
                    shape_refine=config.hand_shape_refine, shading=config.shading,
                    num_cameras=len(capture.cameras) if config.camera_gains else 0)
        model.init_colors_from_images(capture)
        return model

    @torch.no_grad()
    def init_colors_from_images(self, capture: Capture, frame: int = 0) -> None:
        """Start every hand surfel (and object surfels without colours) at the
        median colour of the pixels it projects to in the views where it lands
        on the foreground, so photometric gradients act on geometry from step one.
        """
        groups = [(h.params, self.hand_world(s, frame, refine=False)[0]) for s, h in self.hands.items()]
        if capture.object_colors is None:
            groups += [(o.params, o.world(frame)[0]) for o in self.objects]
        f = capture.frames[frame]
        for params, means in groups:
            pts = means.double().numpy()
            samples = np.full((len(capture.cameras), len(pts), 3), np.nan)
            for c, cam in enumerate(capture.cameras):
                uv, z = cam.project(pts)
                ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
                ij = np.floor(np.nan_to_num(uv)).astype(np.int64)
                ok &= (ij[:, 0] >= 0) & (ij[:, 0] < cam.width) & (ij[:, 1] >= 0) & (ij[:, 1] < cam.height)
                if f.masks is not None:
                    ok[ok] &= f.masks[c][ij[ok, 1], ij[ok, 0]] > 127
                samples[c, ok] = f.images[c][ij[ok, 1], ij[ok, 0]] / 255.0
            seen = ~np.all(np.isnan(samples[..., 0]), axis=0)
            if not seen.any():
                continue
            rgb = np.clip(np.nanmedian(samples[:, seen], axis=0), 0.02, 0.98)
            logits = torch.from_numpy(np.log(rgb / (1 - rgb))).to(params["colors"])
            params["colors"].data[torch.from_numpy(seen)] = logits

    def extend_frames(self, capture: Capture) -> int:
        """Grow to `capture.num_frames` frames (a stream delivered more); returns frames added.

        New frames get their tracked hand meshes and identity object poses
        (a window's start copies the previous frame's pose into them). The
        pose tensors are replaced, so their optimisers must be rebuilt.
        """
        old, new = self.num_frames, capture.num_frames
        if new < old:
            raise ConfigError(f"DyTactModel: capture has {new} frames, fewer than the model's {old}")
        if new == old:
            return 0
        for side in self.sides:
            if side not in capture.hands:
                raise CaptureError(f"{capture.source}: hand {side!r} is no longer tracked")
            mano = capture.hands[side].subset(range(old, new))
            v = posed_vertices(self.hand_models[side], mano, capture.source).to(self.hand_vertices(side, 0))
            setattr(self, f"vertices_{side}", torch.cat([getattr(self, f"vertices_{side}"), v]))
            if self.pose_delta is not None:
                m = getattr(self, f"mano_{side}")
                setattr(self, f"mano_{side}", torch.cat([m, mano_tensor(mano).to(m)]))
                for deltas in (self.pose_delta, self.transl_delta):
                    d = deltas[side]
                    deltas[side] = nn.Parameter(torch.cat([d.detach(), d.new_zeros(new - old, d.shape[1])]))
        for obj in self.objects:
            obj.extend_frames(new)
        return new - old

    # -- per-frame assembly ----------------------------------------------------
    @property
    def sides(self) -> list[str]:
        return list(self.hands.keys())

    @property
    def num_frames(self) -> int:
        return int(self.objects[0].num_frames)

    def hand_vertices(self, side: str, frame: int) -> Tensor:  # [V, 3]
        """The hand mesh at `frame`: tracked, or tracked plus this frame's learnt correction."""
        if self.pose_delta is None:
            return getattr(self, f"vertices_{side}")[frame]
        m = getattr(self, f"mano_{side}")[frame]
        d, dt = self.pose_delta[side][frame], self.transl_delta[side][frame]
        P = d.shape[0] - 3
        betas = m[3 + P:13 + P] if self.shape_delta is None else m[3 + P:13 + P] + self.shape_delta[side]
        out = self.hand_models[side](
            (m[:3] + d[:3])[None], (m[3:3 + P] + d[3:])[None], betas[None], (m[13 + P:] + dt)[None])
        return out.vertices[0]

    def frame_parameters(self) -> list[Tensor]:
        """Every parameter with one row per frame (object poses, hand pose corrections)."""
        out = [t for o in self.objects for t in (o.pose_quats, o.pose_trans)]
        if self.pose_delta is not None:
            out += [d[s] for s in self.sides for d in (self.pose_delta, self.transl_delta)]
        return out

    @torch.no_grad()
    def init_hand_pose_from_previous(self, frame: int) -> None:
        """A new frame starts with the previous frame's correction (the tracker's bias persists)."""
        if self.pose_delta is not None and frame > 0:
            for s in self.sides:
                for d in (self.pose_delta, self.transl_delta):
                    d[s][frame] = d[s][frame - 1]

    def hand_world(self, side: str, frame: int, refine: bool = True,
                   vertices: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """World means [N, 3], quats [N, 4], scales [N, 2] of one hand at `frame`
        (`vertices`: its mesh there, when already posed)."""
        if vertices is None:
            vertices = self.hand_vertices(side, frame)
        means, quats, scales = self.hands[side].world(vertices)
        if refine and self.refine is not None:
            local = frame - self.window_start
            if not 0 <= local < self.refine.num_frames:
                raise ConfigError(
                    f"DyTactModel: frame {frame} is outside the current window starting at {self.window_start} "
                    f"({self.refine.num_frames} frames long)"
                )
            means, quats, scales = self.refine.refine(means, quats, scales, local)
        return means, quats, scales

    def scene(self, frame: int) -> Scene:
        """Every surfel of `frame` in world space; hands first (left, right), then objects."""
        if not 0 <= frame < self.num_frames:
            raise ConfigError(f"DyTactModel: frame {frame} outside [0, {self.num_frames})")
        parts: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = []
        groups: list[Group] = []
        face_scales: dict[str, Tensor] = {}
        hand_vertices: dict[str, Tensor] = {}
        start = 0
        for side, hand in self.hands.items():
            verts = self.hand_vertices(side, frame)
            m, q, s = self.hand_world(side, frame, vertices=verts)
            parts.append((m, q, s, hand.opacities(), hand.colors()))
            name = f"hand_{side}"
            groups.append(Group(name, "hand", start, start + m.shape[0]))
            face_scales[name] = face_frames(verts.detach(), hand.faces)[2]
            hand_vertices[name] = verts
            start += m.shape[0]
        for i, obj in enumerate(self.objects):
            m, q, s = obj.world(frame)
            parts.append((m, q, s, obj.opacities(), obj.colors()))
            groups.append(Group(f"object{i}", "object", start, start + m.shape[0]))
            start += m.shape[0]
        cat = [torch.cat([p[k] for p in parts]) for k in range(5)]
        if self.lighting is not None:
            # Shading follows the geometry; it does not steer it.
            normals = surfel_normals(cat[1].detach())
            for g in groups:
                if g.kind == "object":  # object surfel normals have no set side
                    normals[g.start:g.stop] = outward(normals[g.start:g.stop], cat[0][g.start:g.stop].detach())
            cat[4] = cat[4] * self.lighting(normals)
        return Scene(*cat, groups=groups, face_scales=face_scales, hand_vertices=hand_vertices)

    def camera_gains(self, cams: Tensor) -> Tensor | None:
        """[K, 3] colour gains of training cameras `cams`, their geometric mean over all
        cameras held at 1; None without gains (FitConfig.camera_gains off)."""
        if self.log_gains is None:
            return None
        return torch.exp(self.log_gains - self.log_gains.mean(dim=0, keepdim=True))[cams.to(self.log_gains.device)]

    def group_params(self) -> dict[str, nn.ParameterDict]:
        """Resizable parameters of every group, by group name (what the strategies edit)."""
        out: dict[str, nn.ParameterDict] = {f"hand_{s}": h.params for s, h in self.hands.items()}
        out.update({f"object{i}": o.params for i, o in enumerate(self.objects)})
        return out

    def num_surfels(self) -> int:
        return sum(int(p["means"].shape[0]) for p in self.group_params().values())

    def size_bytes(self) -> int:
        """Bytes of the fitted model: every surfel attribute, pose and MLP weight.

        The posed template vertices are inputs (tracked MANO), not counted."""
        return sum(p.numel() * p.element_size() for p in self.parameters())
