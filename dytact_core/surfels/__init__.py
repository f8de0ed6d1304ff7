"""Surfel groups (hands bound to the mesh, rigid objects), the refinement MLP and density control."""
from __future__ import annotations

from dytact_core.surfels.binding import HandSurfels, bind_to_world, face_frames
from dytact_core.surfels.objects import ObjectSurfels, init_surfel_geometry
from dytact_core.surfels.refine import RefineConfig, RefinementMLP, positional_encoding
from dytact_core.surfels.rotations import (
    matrix_to_quat,
    normalize_quat,
    quat_multiply,
    quat_to_matrix,
    surfel_normals,
)
from dytact_core.surfels.strategy import (
    BindingStrategy,
    ContactGuidedStrategy,
    DefaultStrategy,
    contact_voxel_mask,
    duplicate,
    keep_last_per_face,
    remove,
    reset_opacity,
    restore_params,
    slice_info,
    split,
    update_params_with_optimizer,
)

__all__ = [
    "BindingStrategy",
    "ContactGuidedStrategy",
    "DefaultStrategy",
    "HandSurfels",
    "ObjectSurfels",
    "RefineConfig",
    "RefinementMLP",
    "bind_to_world",
    "contact_voxel_mask",
    "duplicate",
    "face_frames",
    "init_surfel_geometry",
    "keep_last_per_face",
    "matrix_to_quat",
    "normalize_quat",
    "positional_encoding",
    "quat_multiply",
    "quat_to_matrix",
    "remove",
    "reset_opacity",
    "restore_params",
    "slice_info",
    "split",
    "surfel_normals",
    "update_params_with_optimizer",
]
