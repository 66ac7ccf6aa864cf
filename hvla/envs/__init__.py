"""Degraded MuJoCo arm environments (TorchRL and gymnasium) and health samplers."""

import gymnasium

from hvla.envs.arm_env import HEALTH_COMMAND_KEY, MAX_EPISODE_STEPS, DegradedArmEnv
from hvla.envs.health_transforms import (
    PAPER_WEAKNESS_LEVELS,
    FailureOnset,
    FixedHealth,
    HealthSampler,
    RandomHealth,
)
from hvla.envs.sim import ArmSim, SimConfig
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS, TASKS

GYM_ID = "hvla/DegradedArm-v0"
if GYM_ID not in gymnasium.registry:
    gymnasium.register(GYM_ID, entry_point="hvla.envs.gym_env:DegradedArmGymEnv")

__all__ = [
    "GYM_ID",
    "HEALTH_COMMAND_KEY",
    "INIT_STATES_PER_TASK",
    "MAX_EPISODE_STEPS",
    "NUM_TASKS",
    "PAPER_WEAKNESS_LEVELS",
    "TASKS",
    "ArmSim",
    "DegradedArmEnv",
    "FailureOnset",
    "FixedHealth",
    "HealthSampler",
    "RandomHealth",
    "SimConfig",
]
