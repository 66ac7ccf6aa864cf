"""LeRobot feature names for hvla episodes, the per-episode metadata, and step -> frame conversion.

A recorded frame holds the canonical VLA step (two cameras, state, health, action, instruction)
plus per-frame constant ``meta.*`` columns describing the episode. LeRobot v3 has no API for
custom episode-level columns; per-frame constants survive ``resume()``, merges and episode
deletion, which episode-level side files would not.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from hvla.health import NUM_JOINTS, validate_health
from hvla.keys import (
    ACTION_DIM,
    ACTION_KEY,
    CAMERAS,
    HEALTH_KEY,
    INSTRUCTION_KEY,
    JOINT_POS_KEY,
    JOINT_VEL_KEY,
    STATE_DIM,
    STATE_KEY,
    image_key,
)

OBS_HEALTH = "observation.health"
OBS_JOINT_POS = "observation.joint_pos"
OBS_JOINT_VEL = "observation.joint_vel"
#: LeRobot feature name of each camera, in ``CAMERAS`` order.
CAMERA_FEATURES: dict[str, str] = {camera: f"{OBS_IMAGES}.{camera}" for camera in CAMERAS}
#: Where each recorded LeRobot feature comes from in a step TensorDict.
STEP_KEYS: dict[str, NestedKey] = {
    **{CAMERA_FEATURES[camera]: image_key(camera) for camera in CAMERAS},
    OBS_STATE: STATE_KEY,
    OBS_HEALTH: HEALTH_KEY,
    OBS_JOINT_POS: JOINT_POS_KEY,
    OBS_JOINT_VEL: JOINT_VEL_KEY,
    ACTION: ACTION_KEY,
}
#: What a health-conditioned policy reads from a dataset.
POLICY_FEATURES: tuple[str, ...] = (*CAMERA_FEATURES.values(), OBS_STATE, OBS_HEALTH, ACTION)
SUCCESS_KEY: NestedKey = ("next", "success")
#: In a rollout whose recorded ``action`` is a label the env did not necessarily execute (DAgger):
#: the action it executed.
EXECUTED_ACTION_KEY: NestedKey = "executed_action"
#: Per frame: whether the env executed the recorded action; False in the expert-labelled (DAgger)
#: frames the policy drove (DART noise on the expert's own execution does not count). A chunk
#: target is the expert's own plan only up to the first such frame.
ACTION_EXECUTED = "action_executed"

META_TASK_ID = "meta.task_id"
META_INIT_STATE_ID = "meta.init_state_id"
#: Health vector at the episode's first step (``observation.health`` records later changes).
META_INIT_HEALTH = "meta.init_health"
META_DEGRADED_JOINT = "meta.degraded_joint"
META_WEAKNESS = "meta.weakness"
META_SOURCE = "meta.source"
META_SUCCESS = "meta.success"

#: ``meta.degraded_joint`` codes besides a joint index 0..6.
HEALTHY = -1
SEVERAL_JOINTS = -2


class Source(IntEnum):
    """Who produced the actions of an episode; stored as its int code in ``meta.source``."""

    SCRIPTED = 0
    TELEOP = 1
    POLICY = 2
    #: A policy drove (with some chunks from the expert), the scripted expert labelled every frame (DAgger).
    EXPERT_LABELLED = 3


#: A rollout may say who produced it (``Source`` codes, one per step); recording keeps that.
SOURCE_KEY: NestedKey = "episode_source"


@dataclass(frozen=True)
class EpisodeMetadata:
    """What the caller knows about an episode before it runs (success is read from the steps).

    ``degraded_joint`` is the joint index (0..6), ``HEALTHY`` (-1) or ``SEVERAL_JOINTS`` (-2);
    ``weakness`` is the paper's w = 1 - h of the degraded joint (the largest w for several joints,
    0 when healthy). They describe the scenario, which may inject the fault mid-episode, so they are
    not derived from the recorded health.
    """

    task_id: int
    init_state_id: int
    source: Source
    degraded_joint: int = HEALTHY
    weakness: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "source", Source(self.source))
        if not SEVERAL_JOINTS <= self.degraded_joint < NUM_JOINTS:
            raise ValueError(
                f"degraded_joint must be a joint index 0..{NUM_JOINTS - 1}, {HEALTHY} (healthy) "
                f"or {SEVERAL_JOINTS} (several joints), got {self.degraded_joint}"
            )
        if not 0.0 <= self.weakness <= 1.0:
            raise ValueError(f"weakness must lie in [0, 1], got {self.weakness}")
        if self.degraded_joint == HEALTHY and self.weakness != 0.0:
            raise ValueError(
                f"a healthy episode (degraded_joint={HEALTHY}) has weakness 0, got {self.weakness}"
            )


def dataset_features(image_size: tuple[int, int], use_videos: bool) -> dict[str, dict]:
    """LeRobot ``features`` of an hvla dataset; cameras are stored (H, W, C) as LeRobot expects."""
    height, width = image_size
    camera = {
        "dtype": "video" if use_videos else "image",
        "shape": (height, width, 3),
        "names": ["height", "width", "channels"],
    }

    def vector(dtype: str, size: int = 1) -> dict:
        return {"dtype": dtype, "shape": (size,), "names": None}

    return {
        **{name: dict(camera) for name in CAMERA_FEATURES.values()},
        OBS_STATE: vector("float32", STATE_DIM),
        OBS_HEALTH: vector("float32", NUM_JOINTS),
        OBS_JOINT_POS: vector("float32", NUM_JOINTS),
        OBS_JOINT_VEL: vector("float32", NUM_JOINTS),
        ACTION: vector("float32", ACTION_DIM),
        META_TASK_ID: vector("int64"),
        META_INIT_STATE_ID: vector("int64"),
        META_INIT_HEALTH: vector("float32", NUM_JOINTS),
        META_DEGRADED_JOINT: vector("int64"),
        META_WEAKNESS: vector("float32"),
        META_SOURCE: vector("int64"),
        META_SUCCESS: vector("bool"),
        ACTION_EXECUTED: vector("bool"),
    }


def stack_steps(steps: TensorDictBase | Sequence[TensorDictBase]) -> TensorDictBase:
    """A rollout TensorDict of batch size [T] from a rollout or a sequence of step TensorDicts."""
    if not isinstance(steps, TensorDictBase):
        if len(steps) == 0:
            raise ValueError("an episode needs at least one step")
        steps = torch.stack(list(steps))
    if steps.batch_dims != 1 or steps.batch_size[0] == 0:
        raise ValueError(
            f"an episode needs steps stacked along one dimension, got batch size {steps.batch_size}"
        )
    return steps


def episode_success(rollout: TensorDictBase) -> bool:
    """Whether the task was achieved at any step of the rollout."""
    success = rollout.get(SUCCESS_KEY, None)
    if not torch.is_tensor(success):
        raise ValueError(f"the steps have no {SUCCESS_KEY} entry: success cannot be recorded")
    return bool(success.any())


def episode_frames(
    rollout: TensorDictBase, metadata: EpisodeMetadata, success: bool, features: dict[str, dict]
) -> list[dict]:
    """LeRobot frames (``add_frame`` dicts) of a rollout; raises ValueError before anything is written."""
    columns = {name: _step_column(rollout, name, features[name]) for name in STEP_KEYS}
    for step, health in enumerate(columns[OBS_HEALTH]):
        validate_health(health, name=f"{OBS_HEALTH} at step {step}")
    constants = {
        META_TASK_ID: metadata.task_id,
        META_INIT_STATE_ID: metadata.init_state_id,
        META_INIT_HEALTH: columns[OBS_HEALTH][0],
        META_DEGRADED_JOINT: metadata.degraded_joint,
        META_WEAKNESS: metadata.weakness,
        META_SOURCE: int(metadata.source),
        META_SUCCESS: success,
    }
    constants = {
        name: np.array(value, dtype=features[name]["dtype"]).reshape(features[name]["shape"])
        for name, value in constants.items()
    }
    columns[ACTION_EXECUTED] = _executed_column(rollout, columns[ACTION])
    tasks = _instructions(rollout)
    return [
        {**{name: column[step] for name, column in columns.items()}, **constants, "task": tasks[step]}
        for step in range(rollout.batch_size[0])
    ]


def _step_column(rollout: TensorDictBase, name: str, feature: dict) -> np.ndarray:
    """One feature over all steps as numpy, images turned from (3, H, W) to LeRobot's (H, W, 3)."""
    key = STEP_KEYS[name]
    value = rollout.get(key, None)
    if not torch.is_tensor(value):
        raise ValueError(f"the steps have no tensor at {key} (LeRobot feature {name!r})")
    is_image = feature["dtype"] in ("image", "video")
    if is_image:
        height, width, channels = feature["shape"]
        dtype, shape = np.dtype(np.uint8), (channels, height, width)
    else:
        dtype, shape = np.dtype(feature["dtype"]), tuple(feature["shape"])
    array = value.detach().cpu().numpy()
    if array.dtype != dtype or array.shape[1:] != shape:
        raise ValueError(
            f"{key} (LeRobot feature {name!r}) must be {dtype} with per-step shape {shape}, "
            f"got {array.dtype} with per-step shape {array.shape[1:]}"
        )
    return np.ascontiguousarray(array.transpose(0, 2, 3, 1)) if is_image else array


def _executed_column(rollout: TensorDictBase, actions: np.ndarray) -> np.ndarray:
    """Per step (T, 1): whether the executed action is the recorded one (always, without ``EXECUTED_ACTION_KEY``)."""
    executed = rollout.get(EXECUTED_ACTION_KEY, None)
    if executed is None:
        return np.ones((len(actions), 1), dtype=bool)
    return (executed.detach().cpu().numpy() == actions).all(-1, keepdims=True)


def _instructions(rollout: TensorDictBase) -> list[str]:
    """The language instruction of every step."""
    if INSTRUCTION_KEY not in rollout:
        raise ValueError(f"the steps have no {INSTRUCTION_KEY!r}: LeRobot needs a task string per frame")
    value = rollout[INSTRUCTION_KEY]
    tasks = [value] * rollout.batch_size[0] if isinstance(value, str) else list(value)
    if not all(isinstance(task, str) and task for task in tasks):
        raise ValueError(f"{INSTRUCTION_KEY!r} must be a non-empty string at every step, got {value!r}")
    return tasks
