"""The per-joint health vector: names, validation and the paper's weakness level.

h in [0, 1]^7 over J0 (base) ... J6 (hand): 1 is healthy, 0 is a locked joint.
The paper's weakness level is w = 1 - h.
"""

from collections.abc import Sequence

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "J0 (Base)",
    "J1 (Shoulder)",
    "J2 (Upperarm)",
    "J3 (Elbow)",
    "J4 (Forearm)",
    "J5 (Wrist)",
    "J6 (Hand)",
)
NUM_JOINTS = len(JOINT_NAMES)


def validate_health(health: Sequence[float] | np.ndarray, name: str = "health") -> np.ndarray:
    """Return ``health`` as a float64 array of shape (7,), or raise ValueError naming the problem."""
    try:
        array = np.asarray(health, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be {NUM_JOINTS} numbers in [0, 1], got {health!r}") from err
    if array.shape != (NUM_JOINTS,):
        raise ValueError(
            f"{name} must have shape ({NUM_JOINTS},) (one value per joint J0..J6), "
            f"got shape {array.shape}: {array.tolist()}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    outside = (array < 0.0) | (array > 1.0)
    if outside.any():
        bad = {f"J{j}": float(array[j]) for j in np.flatnonzero(outside)}
        raise ValueError(f"{name} must lie in [0, 1] (1 = healthy, 0 = locked), got {bad}")
    return array


def health_from_weakness(joint: int, weakness: float) -> np.ndarray:
    """Health vector with one joint at weakness ``w`` (h_j = 1 - w) and the rest healthy."""
    if not 0 <= joint < NUM_JOINTS:
        raise ValueError(f"joint must be in 0..{NUM_JOINTS - 1}, got {joint}")
    if not 0.0 <= weakness <= 1.0:
        raise ValueError(f"weakness must lie in [0, 1], got {weakness}")
    health = np.ones(NUM_JOINTS)
    health[joint] = 1.0 - weakness
    return health
