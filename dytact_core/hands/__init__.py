"""Hand models behind one interface: the built-in procedural hand and official MANO.

    from dytact_core.hands import load_hand_model
    model = load_hand_model(side="right", kind="procedural")      # or kind="mano"
    out = model(global_orient, hand_pose, betas, transl)           # [B,3] [B,45] [B,10] [B,3]
    out.vertices  # [B, V, 3]      out.joints  # [B, 16, 3]

Both follow MANO's joint order, kinematic tree and parameter layout (see
`skeleton`), and are posed by the same linear blend skinning (`lbs`).
"""
from __future__ import annotations

import os

import torch

from dytact_core.errors import HandModelError
from dytact_core.hands.clamp import clamp_pose
from dytact_core.hands.lbs import batch_rodrigues, lbs
from dytact_core.hands.limits import joint_frames, limit_boxes
from dytact_core.hands.mano import (
    MANO_DIR_ENV,
    export_mano_pickle,
    load_mano_data,
    read_mano_pickle,
    resolve_mano_path,
)
from dytact_core.hands.model import HandModel, HandOutput
from dytact_core.hands.procedural import HandData, build_procedural_hand, mirror_pose
from dytact_core.hands.skeleton import CHAINS, JOINT_NAMES, NUM_BETAS, NUM_JOINTS, PARENTS


def hand_model_from_data(
    data: HandData,
    kind: str,
    use_pca: bool = False,
    num_pca_comps: int = 6,
    flat_hand_mean: bool = True,
    source: str = "procedural",
    dtype: torch.dtype = torch.float32,
) -> HandModel:
    """Wrap MANO-layout arrays in a `HandModel`."""
    return HandModel(
        v_template=data.v_template,
        faces=data.faces,
        shapedirs=data.shapedirs,
        posedirs=data.posedirs,
        J_regressor=data.J_regressor,
        weights=data.weights,
        parents=data.parents,
        side=data.side,
        kind=kind,
        hands_components=data.hands_components,
        hands_mean=data.hands_mean,
        use_pca=use_pca,
        num_pca_comps=num_pca_comps,
        flat_hand_mean=flat_hand_mean,
        source=source,
        dtype=dtype,
    )


def load_hand_model(
    side: str = "right",
    kind: str = "procedural",
    mano_dir: str | os.PathLike | None = None,
    use_pca: bool = False,
    num_pca_comps: int = 6,
    flat_hand_mean: bool = True,
    dtype: torch.dtype = torch.float32,
) -> HandModel:
    """Load a hand model.

    Parameters
    ----------
    side : "left" | "right"
    kind : "procedural" (built in, no files) or "mano" (the official
        MANO_RIGHT.pkl / MANO_LEFT.pkl).
    mano_dir : folder holding the MANO pickles; defaults to the environment
        variable DYTACT_MANO_DIR. Only used with kind="mano".
    use_pca : take `hand_pose` as (B, num_pca_comps) PCA coefficients.
    num_pca_comps : PCA components with `use_pca` (MANO ships 45).
    flat_hand_mean : zero pose is the flat hand (True) or the mean hand (False).
    dtype : floating dtype of the buffers.

    Returns
    -------
    HandModel
    """
    if side not in ("left", "right"):
        raise HandModelError(f"load_hand_model: side {side!r} is not 'left' or 'right'")
    if kind == "procedural":
        return hand_model_from_data(
            build_procedural_hand(side), "procedural", use_pca, num_pca_comps, flat_hand_mean, "procedural", dtype
        )
    if kind == "mano":
        path = resolve_mano_path(side, mano_dir)
        return hand_model_from_data(
            load_mano_data(path, side), "mano", use_pca, num_pca_comps, flat_hand_mean, str(path), dtype
        )
    raise HandModelError(f"load_hand_model: kind {kind!r} is not 'procedural' or 'mano'")


__all__ = [
    "CHAINS",
    "HandData",
    "HandModel",
    "HandOutput",
    "JOINT_NAMES",
    "MANO_DIR_ENV",
    "NUM_BETAS",
    "NUM_JOINTS",
    "PARENTS",
    "batch_rodrigues",
    "build_procedural_hand",
    "clamp_pose",
    "export_mano_pickle",
    "hand_model_from_data",
    "joint_frames",
    "limit_boxes",
    "lbs",
    "load_hand_model",
    "load_mano_data",
    "mirror_pose",
    "read_mano_pickle",
    "resolve_mano_path",
]
