"""Semantic class ids used everywhere in orchard-yield (the HAPT3D training ids = HOPS raw id - 1)."""

from __future__ import annotations

import numpy as np

VOID = 0
GROUND = 1
CANOPY = 2
APPLE = 3  # "fruit" in the paper
TRUNK = 4
POLE = 5

NUM_CLASSES = 6  # including void
CLASS_NAMES = ("void", "ground", "canopy", "apple", "trunk", "pole")
THING_CLASSES = (APPLE, TRUNK)
STUFF_CLASSES = (GROUND, CANOPY, POLE)

# HOPS raw semantic ids: 2 ground, 3 canopy, 4 apple, 5 trunk, 6 pole; 0, 1 and >= 7 are void.
HOPS_RAW_MIN = 2
HOPS_RAW_MAX = 6

# ASPRS LAS classification codes written for each class (LAS 1.4 table; user-defined codes >= 64).
LAS_CLASSIFICATION = {VOID: 1, GROUND: 2, CANOPY: 5, APPLE: 64, TRUNK: 65, POLE: 66}

# Preview colours per class (RGB uint8).
CLASS_COLORS = np.array(
    [
        [128, 128, 128],  # void
        [150, 105, 60],  # ground
        [40, 160, 40],  # canopy
        [230, 30, 30],  # apple
        [110, 60, 20],  # trunk
        [60, 110, 230],  # pole
    ],
    dtype=np.uint8,
)


def hops_raw_to_train(raw: np.ndarray) -> np.ndarray:
    """Map HOPS raw semantic ids (2..6) to training ids (1..5); everything else to void (0)."""
    raw = np.asarray(raw)
    r = np.rint(raw).astype(np.int64)
    out = np.where((r >= HOPS_RAW_MIN) & (r <= HOPS_RAW_MAX), r - 1, VOID)
    return out.astype(np.int32)


def train_to_hops_raw(sem: np.ndarray) -> np.ndarray:
    """Map training ids (1..5) back to HOPS raw ids (2..6); void becomes raw 0."""
    sem = np.asarray(sem).astype(np.int64)
    return np.where(sem > 0, sem + 1, 0).astype(np.int32)
