"""Degraded arm environments (TorchRL and gymnasium; our MuJoCo suite or LIBERO) and health samplers."""

import gymnasium

from hvla.envs.action_noise import ExecutionNoise
from hvla.envs.arm_env import (
    ENV_BACKENDS,
    HEALTH_COMMAND_KEY,
    MAX_EPISODE_STEPS,
    DegradedArmEnv,
    EnvBackend,
    make_simulation,
)
from hvla.envs.health_transforms import (
    PAPER_WEAKNESS_LEVELS,
    FailureOnset,
    FixedHealth,
    HealthDistribution,
    HealthSampler,
    RandomHealth,
)
from hvla.envs.proprio_window import ProprioFrame, proprio_window
from hvla.envs.sim import ArmSim, SimConfig, Simulation
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS, TASKS

GYM_ID = "hvla/DegradedArm-v0"
if GYM_ID not in gymnasium.registry:
    gymnasium.register(GYM_ID, entry_point="hvla.envs.gym_env:DegradedArmGymEnv")

__all__ = [
    "ENV_BACKENDS",
    "GYM_ID",
    "HEALTH_COMMAND_KEY",
    "INIT_STATES_PER_TASK",
    "MAX_EPISODE_STEPS",
    "NUM_TASKS",
    "PAPER_WEAKNESS_LEVELS",
    "TASKS",
    "ArmSim",
    "DegradedArmEnv",
    "EnvBackend",
    "ExecutionNoise",
    "FailureOnset",
    "FixedHealth",
    "HealthDistribution",
    "HealthSampler",
    "ProprioFrame",
    "RandomHealth",
    "SimConfig",
    "Simulation",
    "make_simulation",
    "proprio_window",
]
