"""`HandModel`: one torch module for the procedural hand and official MANO."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor, nn

from dytact_core.errors import HandModelError
from dytact_core.hands.clamp import clamp_pose
from dytact_core.hands.lbs import lbs
from dytact_core.hands.skeleton import JOINT_NAMES, NUM_BETAS, NUM_JOINTS, NUM_POSE_PARAMS, PARENTS


class HandOutput(NamedTuple):
    """Posed hand: vertices (B, V, 3) and joints (B, 16, 3), in metres."""

    vertices: Tensor
    joints: Tensor


def _check(name: str, value: Tensor, batch: int | None, width: int, where: str) -> Tensor:
    if not isinstance(value, Tensor):
        raise HandModelError(f"{where}: {name} must be a torch tensor [B, {width}], got {type(value).__name__}")
    if value.dim() != 2 or value.shape[1] != width or (batch is not None and value.shape[0] != batch):
        expected = f"[{batch if batch is not None else 'B'}, {width}]"
        raise HandModelError(f"{where}: {name} has shape {list(value.shape)}, expected {expected}")
    return value


class HandModel(nn.Module):
    """MANO-layout hand: LBS over a template, shape and pose blend shapes.

    Parameters
    ----------
    v_template : (V, 3) rest template.
    faces : (F, 3) integer triangles, outward winding.
    shapedirs : (V, 3, 10) shape blend shapes.
    posedirs : (V, 3, 135) pose correctives (MANO pickle layout).
    J_regressor : (16, V) dense array or scipy sparse matrix.
    weights : (V, 16) skinning weights.
    parents : (16,) kinematic tree, -1 for the root (must equal MANO's).
    side : "left" | "right".
    kind : "procedural" | "mano", for messages and bookkeeping.
    hands_components : (45, 45) PCA pose directions (rows).
    hands_mean : (45,) mean pose, added when `flat_hand_mean` is False.
    use_pca : if True, `hand_pose` is (B, num_pca_comps) PCA coefficients.
    num_pca_comps : number of PCA components used with `use_pca`.
    flat_hand_mean : if True the zero pose is the flat hand, else the mean hand.
    source : where the data came from (file path or "procedural").

    Attributes (buffers)
    --------------------
    v_template (V, 3), faces (F, 3) long, shapedirs (V, 3, 10),
    posedirs (V, 3, 135), J_regressor (16, V) dense, weights (V, 16),
    hands_components (45, 45), hands_mean (45,). `parents` is an (16,) int64
    numpy array; `side`, `kind`, `num_betas` (10) are plain attributes.
    """

    def __init__(
        self,
        v_template: np.ndarray,
        faces: np.ndarray,
        shapedirs: np.ndarray,
        posedirs: np.ndarray,
        J_regressor: np.ndarray | sp.spmatrix,
        weights: np.ndarray,
        parents: np.ndarray,
        side: str,
        kind: str,
        hands_components: np.ndarray,
        hands_mean: np.ndarray,
        use_pca: bool = False,
        num_pca_comps: int = 6,
        flat_hand_mean: bool = True,
        source: str = "procedural",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        if side not in ("left", "right"):
            raise HandModelError(f"{source}: side {side!r} is not 'left' or 'right'")
        if sp.issparse(J_regressor):
            J_regressor = J_regressor.toarray()
        v_template = np.asarray(v_template, dtype=np.float64)
        num_v = v_template.shape[0] if v_template.ndim == 2 else -1
        expected = {
            "v_template": (v_template, (num_v, 3)),
            "faces": (np.asarray(faces), (None, 3)),
            "shapedirs": (np.asarray(shapedirs), (num_v, 3, NUM_BETAS)),
            "posedirs": (np.asarray(posedirs), (num_v, 3, 9 * (NUM_JOINTS - 1))),
            "J_regressor": (np.asarray(J_regressor), (NUM_JOINTS, num_v)),
            "weights": (np.asarray(weights), (num_v, NUM_JOINTS)),
            "parents": (np.asarray(parents), (NUM_JOINTS,)),
            "hands_components": (np.asarray(hands_components), (None, NUM_POSE_PARAMS)),
            "hands_mean": (np.asarray(hands_mean), (NUM_POSE_PARAMS,)),
        }
        for name, (arr, shape) in expected.items():
            if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                want = tuple("*" if s is None else s for s in shape)
                raise HandModelError(f"{source}: {name} has shape {arr.shape}, expected {want}")
        faces_arr = np.asarray(faces).astype(np.int64)
        if faces_arr.size and (faces_arr.min() < 0 or faces_arr.max() >= num_v):
            raise HandModelError(
                f"{source}: faces index vertices {faces_arr.min()}..{faces_arr.max()}, the model has {num_v}"
            )
        if tuple(int(p) for p in np.asarray(parents).ravel()[1:]) != PARENTS[1:]:
            raise HandModelError(
                f"{source}: kinematic tree {np.asarray(parents).tolist()} is not MANO's {list(PARENTS)}"
            )
        max_comps = np.asarray(hands_components).shape[0]
        if use_pca and not 1 <= num_pca_comps <= max_comps:
            raise HandModelError(f"{source}: num_pca_comps={num_pca_comps} is outside 1..{max_comps}")

        def buf(name: str, arr: np.ndarray) -> None:
            self.register_buffer(name, torch.as_tensor(np.asarray(arr, dtype=np.float64), dtype=dtype))

        buf("v_template", v_template)
        self.register_buffer("faces", torch.as_tensor(faces_arr, dtype=torch.long))
        buf("shapedirs", shapedirs)
        buf("posedirs", posedirs)
        buf("J_regressor", J_regressor)
        buf("weights", weights)
        buf("hands_components", hands_components)
        buf("hands_mean", hands_mean)
        self.parents = np.array(PARENTS, dtype=np.int64)
        self.parents.setflags(write=False)
        self.side = side
        self.kind = kind
        self.source = source
        self.num_betas = NUM_BETAS
        self.num_joints = NUM_JOINTS
        self.joint_names = JOINT_NAMES
        self.use_pca = bool(use_pca)
        self.num_pca_comps = int(num_pca_comps)
        self.flat_hand_mean = bool(flat_hand_mean)

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def pose_dim(self) -> int:
        """Width of `hand_pose`: 45, or `num_pca_comps` with the PCA option."""
        return self.num_pca_comps if self.use_pca else NUM_POSE_PARAMS

    def full_hand_pose(
        self,
        hand_pose: Tensor,  # [B, pose_dim]
    ) -> Tensor:  # [B, 45]
        """Axis-angle of joints 1..15 from the input pose (PCA and mean applied)."""
        if self.use_pca:
            hand_pose = hand_pose @ self.hands_components[: self.num_pca_comps]
        if not self.flat_hand_mean:
            hand_pose = hand_pose + self.hands_mean
        return hand_pose

    def rest_joints(
        self,
        betas: Tensor | None = None,  # [B, 10]
    ) -> Tensor:  # [16, 3] or [B, 16, 3]
        """Rest-pose joints J_reg (T + S beta); (16, 3) without betas."""
        if betas is None:
            return self.J_regressor @ self.v_template
        _check("betas", betas, None, NUM_BETAS, f"{self.kind} hand ({self.side})")
        shaped = self.v_template + torch.einsum("bk,vck->bvc", betas.to(self.v_template.dtype), self.shapedirs)
        return torch.einsum("jv,bvc->bjc", self.J_regressor, shaped)

    def clamp_pose(
        self,
        hand_pose: Tensor,  # [B, 45]
    ) -> Tensor:  # [B, 45]
        """Clamp a full (B, 45) axis-angle pose to plausible limits in this model's frames."""
        return clamp_pose(hand_pose, self.side, self.rest_joints())

    def forward(
        self,
        global_orient: Tensor,  # [B, 3]
        hand_pose: Tensor,  # [B, 45] (or [B, num_pca_comps] with use_pca)
        betas: Tensor | None = None,  # [B, 10]
        transl: Tensor | None = None,  # [B, 3]
    ) -> HandOutput:
        """Pose the hand.

        Parameters
        ----------
        global_orient : (B, 3) axis-angle of the wrist, pivoting about J_0(beta).
        hand_pose : (B, 45) axis-angle of joints 1..15, or (B, num_pca_comps)
            PCA coefficients when the model was built with `use_pca`.
        betas : (B, 10) shape coefficients; zeros when omitted.
        transl : (B, 3) translation added last; zeros when omitted.

        Returns
        -------
        HandOutput(vertices (B, V, 3), joints (B, 16, 3)). Inputs are cast to
        the model's dtype (use `model.double()` for float64).
        """
        where = f"{self.kind} hand ({self.side})"
        _check("global_orient", global_orient, None, 3, where)
        batch = global_orient.shape[0]
        _check("hand_pose", hand_pose, batch, self.pose_dim, where)
        dtype, device = self.v_template.dtype, self.v_template.device
        if betas is None:
            betas = torch.zeros(batch, NUM_BETAS, dtype=dtype, device=device)
        _check("betas", betas, batch, NUM_BETAS, where)
        if transl is None:
            transl = torch.zeros(batch, 3, dtype=dtype, device=device)
        _check("transl", transl, batch, 3, where)

        pose = self.full_hand_pose(hand_pose.to(dtype))
        full_pose = torch.cat([global_orient.to(dtype), pose], dim=1).view(batch, NUM_JOINTS, 3)
        vertices, joints = lbs(
            betas.to(dtype),
            full_pose,
            self.v_template,
            self.shapedirs,
            self.posedirs,
            self.J_regressor,
            PARENTS,
            self.weights,
        )
        offset = transl.to(dtype)[:, None, :]
        return HandOutput(vertices=vertices + offset, joints=joints + offset)

    def extra_repr(self) -> str:
        return (
            f"kind={self.kind}, side={self.side}, V={self.num_vertices}, F={int(self.faces.shape[0])}, "
            f"use_pca={self.use_pca}, flat_hand_mean={self.flat_hand_mean}, source={self.source}"
        )
