"""MANO's kinematic tree and joint order, shared by every hand model.

Joint order (MANO): 0 wrist; 1-3 index; 4-6 middle; 7-9 pinky; 10-12 ring;
13-15 thumb. Within a finger the three joints run from the hand outwards
(for the fingers MCP, PIP, DIP; for the thumb CMC, MCP, IP). Fingertips are
not joints.
"""
from __future__ import annotations

JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)

PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)

NUM_JOINTS = 16
NUM_BETAS = 10
NUM_POSE_PARAMS = 45  # 15 non-root joints x axis-angle

# Chains in MANO order: (name, three joint indices from the palm outwards).
CHAINS: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("index", (1, 2, 3)),
    ("middle", (4, 5, 6)),
    ("pinky", (7, 8, 9)),
    ("ring", (10, 11, 12)),
    ("thumb", (13, 14, 15)),
)
