"""TensorDict keys and sizes shared by envs, data, modules and objectives.

The layout is TorchRL's canonical VLA schema (``torchrl.data.vla``) plus the
per-joint health vector at ``("observation", "health")``.
"""

from tensordict.utils import NestedKey
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

HEALTH_KEY: NestedKey = ("observation", "health")
#: The arm's seven joint angles (rad) and velocities (rad/s), J0..J6: proprioception for
#: estimators and per-step controllers; the policy's own state stays ``STATE_KEY``.
JOINT_POS_KEY: NestedKey = ("observation", "joint_pos")
JOINT_VEL_KEY: NestedKey = ("observation", "joint_vel")
#: The torques (N m) the arm's controller last commanded its seven motors, before the motors' health
#: scales them: what a real arm's controller knows of its own commands. A weak motor shows in them
#: even at rest (holding a weak shoulder up against gravity takes 1/h times the healthy torque, up to the motor limit).
JOINT_TORQUE_KEY: NestedKey = ("observation", "joint_torque")
#: A health estimate [7] in [0, 1] (``hvla.modules.HealthEstimator``), read by a policy built with
#: ``health_key=HEALTH_ESTIMATE_KEY`` in place of the true ``HEALTH_KEY``.
HEALTH_ESTIMATE_KEY: NestedKey = ("observation", "health_estimate")
#: One step of the arm's motion [1, PROPRIO_FRAME_DIM] and the window of the last steps [K, PROPRIO_FRAME_DIM]
#: (``hvla.envs.proprio_window``): joint_pos, joint_vel, joint_torque, state and the action that led to them.
PROPRIO_FRAME_KEY: NestedKey = ("observation", "proprio_frame")
PROPRIO_WINDOW_KEY: NestedKey = ("observation", "proprio_window")
#: Camera names, in the order models and datasets use them.
CAMERAS: tuple[str, ...] = ("agentview", "wrist")
#: eef position (3), eef axis-angle (3), gripper finger qpos (2), as LIBERO.
STATE_DIM = 8
#: eef delta position (3), eef delta axis-angle (3), gripper (-1 open, +1 close).
ACTION_DIM = 7
PROPRIO_FRAME_DIM = 7 + 7 + 7 + STATE_DIM + ACTION_DIM
#: Actions predicted per policy query (executed open-loop).
CHUNK_SIZE = 8


def image_key(camera: str) -> NestedKey:
    """Key of one camera's uint8 [3, H, W] image."""
    return (*IMAGE_KEY, camera)


__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_DIM",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "CAMERAS",
    "CHUNK_SIZE",
    "HEALTH_ESTIMATE_KEY",
    "HEALTH_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "JOINT_POS_KEY",
    "JOINT_TORQUE_KEY",
    "JOINT_VEL_KEY",
    "PROPRIO_FRAME_DIM",
    "PROPRIO_FRAME_KEY",
    "PROPRIO_WINDOW_KEY",
    "STATE_DIM",
    "STATE_KEY",
    "image_key",
]
