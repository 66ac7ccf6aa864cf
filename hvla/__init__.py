"""hvla: malfunction-aware (health-conditioned) VLA policies on degraded robot arms."""

import os

# Headless by default. Our renderer reads MUJOCO_GL when it makes its context (whatever imported
# mujoco first); robosuite (LIBERO) reads it when it is imported. Set MUJOCO_GL=glfw (or osmesa)
# before importing hvla to override.
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasterizer (llvmpipe, what EGL gives without a GPU) draws our small frames
# fastest in the calling thread: its worker threads cost more in hand-offs than they save and
# compete with the physics (benchmarks/env_throughput.py compares). Other GL drivers ignore it.
os.environ.setdefault("LP_NUM_THREADS", "0")

from hvla.health import JOINT_NAMES, NUM_JOINTS, health_from_weakness, validate_health
from hvla.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM,
    CAMERAS,
    CHUNK_SIZE,
    HEALTH_KEY,
    INSTRUCTION_KEY,
    STATE_DIM,
    STATE_KEY,
    image_key,
)

__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_DIM",
    "CAMERAS",
    "CHUNK_SIZE",
    "HEALTH_KEY",
    "INSTRUCTION_KEY",
    "JOINT_NAMES",
    "NUM_JOINTS",
    "STATE_DIM",
    "STATE_KEY",
    "health_from_weakness",
    "image_key",
    "validate_health",
]
