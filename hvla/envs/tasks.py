"""The ten LIBERO-Spatial-like tasks and their fixed, versioned initial states.

Every task shows the same objects (two identical black bowls, a plate, a ramekin, a cookie
box, a wooden cabinet with an open top drawer, a flat stove) in its own layout, so that only
the instruction tells which bowl to move. Each task has 50 initial states: small pose
perturbations of its layout, generated once by :func:`generate_init_states` and shipped as
``assets/init_states_v1.npz`` (like LIBERO's init files). A test regenerates them and checks
the shipped file has not drifted.
"""

from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from hvla.envs.scene import (
    BOWL,
    BOWLS,
    CABINET_HALF,
    COOKIE_BOX_HALF,
    DRAWER_HALF,
    DRAWER_OFFSET_X,
    FIXTURES,
    PLATE_RADIUS,
    RAMEKIN_RADIUS,
    STOVE_HALF,
    SUPPORT_HEIGHTS,
)

NUM_TASKS = 10
INIT_STATES_PER_TASK = 50
INIT_STATES_VERSION = 1
#: The one split of every task's init states. Training data (demonstrations, DAgger rollouts, RL
#: episodes) starts from ``TRAIN_INIT_STATES``, every evaluation from ``EVAL_INIT_STATES``, so no
#: reported success is measured on a start that a policy was trained on.
TRAIN_INIT_STATES = range(0, 30)
EVAL_INIT_STATES = range(30, INIT_STATES_PER_TASK)
INIT_STATE_SPLITS = {"train": TRAIN_INIT_STATES, "eval": EVAL_INIT_STATES}
INIT_STATES_PATH = Path(__file__).parent / "assets" / f"init_states_v{INIT_STATES_VERSION}.npz"


def check_init_states(init_states: Iterable[int], split: str, what: str) -> None:
    """Raise ValueError naming ``what`` unless every init state lies in ``split`` (``"train"`` or ``"eval"``)."""
    allowed = INIT_STATE_SPLITS[split]
    outside = sorted({int(s) for s in init_states} - set(allowed))
    if outside:
        raise ValueError(
            f"{what} uses init states {outside[:8]}{' ...' if len(outside) > 8 else ''} outside the {split} split "
            f"{allowed.start}..{allowed.stop - 1} (hvla.envs.tasks.INIT_STATE_SPLITS): training and evaluation "
            f"starts must not overlap"
        )


#: Uniform perturbation of every object's xy (m) and yaw (rad) across init states.
POSITION_NOISE = 0.01
YAW_NOISE = 0.1
#: The table top spans this xy box; every footprint must stay inside it.
TABLE_XY = ((0.15, -0.6), (1.2, 0.6))


@dataclass(frozen=True)
class BowlPlacement:
    """Where a bowl starts: on the table at ``xy``, or on a fixture (``support`` names it)."""

    support: str = "table"
    xy: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Task:
    """One task: its instruction and its layout (fixture poses x, y, yaw and the two bowls)."""

    instruction: str
    fixtures: dict[str, tuple[float, float, float]]
    target: BowlPlacement
    distractor: BowlPlacement


def _task(instruction: str, target: BowlPlacement, distractor: BowlPlacement, **fixtures) -> Task:
    return Task(f"pick up the black bowl {instruction} and place it on the plate", fixtures, target, distractor)


TASKS: tuple[Task, ...] = (
    _task(
        "between the plate and the ramekin",
        BowlPlacement("table", (0.50, -0.01)),
        BowlPlacement("table", (0.36, 0.30)),
        plate=(0.50, -0.20, 0.0), ramekin=(0.50, 0.17, 0.0), cookie_box=(0.68, -0.02, 0.0),
        cabinet=(0.95, 0.25, 0.0), stove=(0.90, -0.25, 0.0),
    ),
    _task(
        "next to the ramekin",
        BowlPlacement("table", (0.60, 0.18)),
        BowlPlacement("table", (0.45, -0.05)),
        plate=(0.62, -0.20, 0.0), ramekin=(0.45, 0.18, 0.0), cookie_box=(0.36, -0.28, 0.0),
        cabinet=(0.98, 0.10, 0.0), stove=(0.90, -0.27, 0.0),
    ),
    _task(
        "from table center",
        BowlPlacement("table", (0.55, 0.0)),
        BowlPlacement("table", (0.40, 0.26)),
        plate=(0.45, -0.22, 0.0), ramekin=(0.76, 0.22, 0.0), cookie_box=(0.72, -0.20, np.pi / 2),
        cabinet=(1.0, 0.0, 0.0), stove=(0.58, 0.27, 0.0),
    ),
    _task(
        "on the cookie box",
        BowlPlacement("cookie_box"),
        BowlPlacement("table", (0.42, -0.04)),
        plate=(0.62, -0.20, 0.0), ramekin=(0.40, 0.25, 0.0), cookie_box=(0.60, 0.14, 0.0),
        cabinet=(1.0, 0.20, 0.0), stove=(0.42, -0.27, 0.0),
    ),
    _task(
        "in the top drawer of the wooden cabinet",
        BowlPlacement("cabinet_drawer"),
        BowlPlacement("table", (0.42, 0.0)),
        plate=(0.50, -0.22, 0.0), ramekin=(0.40, 0.24, 0.0), cookie_box=(0.74, -0.22, 0.0),
        cabinet=(0.88, 0.16, 0.0), stove=(0.95, -0.20, 0.0),
    ),
    _task(
        "on the ramekin",
        BowlPlacement("ramekin"),
        BowlPlacement("table", (0.42, -0.05)),
        plate=(0.62, -0.20, 0.0), ramekin=(0.56, 0.15, 0.0), cookie_box=(0.38, 0.27, 0.0),
        cabinet=(1.0, 0.18, 0.0), stove=(0.88, -0.22, 0.0),
    ),
    _task(
        "next to the cookie box",
        BowlPlacement("table", (0.50, 0.20)),
        BowlPlacement("table", (0.42, -0.06)),
        plate=(0.62, -0.18, 0.0), ramekin=(0.74, 0.0, 0.0), cookie_box=(0.66, 0.22, 0.0),
        cabinet=(1.02, 0.22, 0.0), stove=(0.40, -0.28, 0.0),
    ),
    _task(
        "on the stove",
        BowlPlacement("stove"),
        BowlPlacement("table", (0.40, -0.10)),
        plate=(0.62, -0.18, 0.0), ramekin=(0.36, 0.24, 0.0), cookie_box=(0.80, 0.05, np.pi / 2),
        cabinet=(1.0, -0.22, 0.0), stove=(0.56, 0.20, 0.0),
    ),
    _task(
        "next to the plate",
        BowlPlacement("table", (0.55, 0.07)),
        BowlPlacement("table", (0.38, 0.26)),
        plate=(0.55, -0.12, 0.0), ramekin=(0.72, 0.22, 0.0), cookie_box=(0.38, -0.27, 0.0),
        cabinet=(1.0, 0.0, 0.0), stove=(0.78, -0.27, 0.0),
    ),
    _task(
        "on the wooden cabinet",
        BowlPlacement("cabinet_top"),
        BowlPlacement("table", (0.42, -0.05)),
        plate=(0.52, -0.22, 0.0), ramekin=(0.36, 0.26, 0.0), cookie_box=(0.74, -0.18, np.pi / 2),
        cabinet=(0.74, 0.18, 0.0), stove=(0.95, -0.15, 0.0),
    ),
)
assert len(TASKS) == NUM_TASKS


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _bowl_pose(placement: BowlPlacement, fixtures: dict[str, np.ndarray], yaw: float) -> np.ndarray:
    """Free-joint qpos (x, y, z, quat) of a bowl resting on its support."""
    if placement.support == "table":
        xy = np.asarray(placement.xy)
    elif placement.support in ("cabinet_top", "cabinet_drawer"):
        x, y, cabinet_yaw = fixtures["cabinet"]
        offset = DRAWER_OFFSET_X if placement.support == "cabinet_drawer" else 0.0
        xy = np.array([x + offset * np.cos(cabinet_yaw), y + offset * np.sin(cabinet_yaw)])
    else:
        xy = fixtures[placement.support][:2]
    z = SUPPORT_HEIGHTS[placement.support] + 1e-4
    return np.concatenate([xy, [z], _yaw_quat(yaw)])


def layout(task_id: int, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Fixture poses (x, y, yaw) and bowl qpos of a task, perturbed when ``rng`` is given."""
    task = TASKS[task_id]
    noise = (lambda n: rng.uniform(-1, 1, n)) if rng is not None else (lambda n: np.zeros(n))
    fixtures = {
        name: np.asarray(task.fixtures[name]) + noise(3) * [POSITION_NOISE, POSITION_NOISE, YAW_NOISE]
        for name in FIXTURES
    }
    bowls = {}
    for name, placement in zip(BOWLS, (task.target, task.distractor), strict=True):
        jitter = noise(3) * [POSITION_NOISE, POSITION_NOISE, np.pi]
        moved = BowlPlacement(placement.support, tuple(np.asarray(placement.xy) + jitter[:2]))
        bowls[name] = _bowl_pose(moved, fixtures, jitter[2])
    return {**fixtures, **bowls}


def footprints(poses: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Axis-aligned xy boxes (name, low, high) of everything standing on the table."""
    boxes = []

    def box(name: str, centre, half_x: float, half_y: float, yaw: float = 0.0) -> None:
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        half = np.array([c * half_x + s * half_y, s * half_x + c * half_y])
        boxes.append((name, np.asarray(centre) - half, np.asarray(centre) + half))

    box("plate", poses["plate"][:2], PLATE_RADIUS, PLATE_RADIUS)
    box("ramekin", poses["ramekin"][:2], RAMEKIN_RADIUS, RAMEKIN_RADIUS)
    box("cookie_box", poses["cookie_box"][:2], *COOKIE_BOX_HALF[:2], poses["cookie_box"][2])
    box("stove", poses["stove"][:2], *STOVE_HALF[:2], poses["stove"][2])
    x, y, yaw = poses["cabinet"]
    box("cabinet", (x, y), CABINET_HALF[0], CABINET_HALF[1], yaw)
    drawer = (x + DRAWER_OFFSET_X * np.cos(yaw), y + DRAWER_OFFSET_X * np.sin(yaw))
    box("cabinet_drawer", drawer, DRAWER_HALF[0], DRAWER_HALF[1], yaw)
    for name in BOWLS:
        pose = poses[name]
        if pose[2] < 1e-3:  # resting on the table, not on a fixture
            box(name, pose[:2], BOWL.rim_radius, BOWL.rim_radius)
    return boxes


def collisions(poses: dict[str, np.ndarray]) -> list[str]:
    """Pairs of footprints that overlap, and footprints that leave the table."""
    boxes = footprints(poses)
    problems = [
        f"{a} overlaps {b}"
        for i, (a, low_a, high_a) in enumerate(boxes)
        for b, low_b, high_b in boxes[i + 1 :]
        if {a, b} != {"cabinet", "cabinet_drawer"} and np.all(low_a < high_b) and np.all(low_b < high_a)
    ]
    table_low, table_high = np.asarray(TABLE_XY)
    problems += [f"{name} leaves the table" for name, low, high in boxes if np.any(low < table_low) or np.any(high > table_high)]
    return problems


def generate_init_states(seed: int = 0, max_tries: int = 1000) -> dict[str, np.ndarray]:
    """Deterministically draw the 10 x 50 initial states: fixture poses [T, N, 5, 3] and bowl qpos [T, N, 2, 7].

    Perturbations whose footprints collide are redrawn.
    """
    rng = np.random.default_rng(seed)
    fixtures = np.zeros((NUM_TASKS, INIT_STATES_PER_TASK, len(FIXTURES), 3))
    bowls = np.zeros((NUM_TASKS, INIT_STATES_PER_TASK, len(BOWLS), 7))
    for task_id in range(NUM_TASKS):
        for index in range(INIT_STATES_PER_TASK):
            for _ in range(max_tries):
                poses = layout(task_id, rng)
                if not collisions(poses):
                    break
            else:
                raise RuntimeError(f"task {task_id}: no collision-free perturbation in {max_tries} draws")
            fixtures[task_id, index] = [poses[name] for name in FIXTURES]
            bowls[task_id, index] = [poses[name] for name in BOWLS]
    return {"fixtures": fixtures, "bowls": bowls, "seed": np.array(seed)}


@cache
def load_init_states() -> dict[str, np.ndarray]:
    """The shipped init states (see module docstring)."""
    with np.load(INIT_STATES_PATH) as data:
        return {key: data[key] for key in data.files}


def write_init_states(path: Path = INIT_STATES_PATH, seed: int = 0) -> None:
    """Regenerate the shipped init-state file (run ``python -m hvla.envs.tasks``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **generate_init_states(seed))


if __name__ == "__main__":
    write_init_states()
    print(f"wrote {INIT_STATES_PATH}")
