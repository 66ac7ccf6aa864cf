"""A gymnasium view of the same simulation, registered as ``hvla/DegradedArm-v0``.

Observations follow gymnasium / LeRobot conventions (HWC uint8 images); ``info["is_success"]``
reports the On-plate predicate. Reset options: ``task_id``, ``init_state_id``, ``health``.
"""

from typing import Any

import gymnasium as gym
import numpy as np

from hvla.envs.sim import ArmSim, SimConfig
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS, TASKS
from hvla.health import NUM_JOINTS, validate_health
from hvla.keys import ACTION_DIM, CAMERAS, STATE_DIM


class DegradedArmGymEnv(gym.Env):
    """The degraded arm as a ``gymnasium.Env`` (see :class:`hvla.envs.DegradedArmEnv` for TorchRL)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task_id: int | None = None,
        image_size: int = 128,
        cameras: tuple[str, ...] = CAMERAS,
        health: np.ndarray | None = None,
        max_episode_steps: int = 220,
        render_mode: str | None = "rgb_array",
    ) -> None:
        self.sim = ArmSim(SimConfig(image_size=image_size, cameras=tuple(cameras)))
        self.task_id = task_id
        self.default_health = validate_health(np.ones(NUM_JOINTS) if health is None else health)
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        image = gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                **{camera: image for camera in cameras},
                "state": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), dtype=np.float32),
                "health": gym.spaces.Box(0.0, 1.0, (NUM_JOINTS,), dtype=np.float32),
                "joint_pos": gym.spaces.Box(-np.inf, np.inf, (NUM_JOINTS,), dtype=np.float32),
                "joint_vel": gym.spaces.Box(-np.inf, np.inf, (NUM_JOINTS,), dtype=np.float32),
                "joint_torque": gym.spaces.Box(-np.inf, np.inf, (NUM_JOINTS,), dtype=np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self._elapsed = 0

    def _observation(self) -> dict[str, np.ndarray]:
        images = {camera: image.transpose(1, 2, 0) for camera, image in self.sim.images().items()}
        data = self.sim.data
        return {
            **images,
            "state": self.sim.state(),
            "health": self.sim.health.astype(np.float32),
            "joint_pos": data.qpos[:NUM_JOINTS].astype(np.float32),
            "joint_vel": data.qvel[:NUM_JOINTS].astype(np.float32),
            "joint_torque": self.sim.joint_torques().astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        task_id = options.get("task_id", self.task_id)
        if task_id is None:
            task_id = int(self.np_random.integers(NUM_TASKS))
        init_state_id = options.get("init_state_id", int(self.np_random.integers(INIT_STATES_PER_TASK)))
        self.sim.reset(int(task_id), int(init_state_id), options.get("health", self.default_health))
        self._elapsed = 0
        info = {"task_id": task_id, "init_state_id": init_state_id, "instruction": TASKS[task_id].instruction}
        return self._observation(), info

    def step(self, action: np.ndarray):
        physics_ok = self.sim.step(action)
        self._elapsed += 1
        success = physics_ok and self.sim.success()
        truncated = not success and (not physics_ok or self._elapsed >= self.max_episode_steps)
        info = {"is_success": success, "physics_ok": physics_ok}
        return self._observation(), float(success), success, truncated, info

    def render(self) -> np.ndarray:
        if not self.sim.config.cameras:
            raise RuntimeError("this env was built without cameras (cameras=())")
        return self.sim.images()[self.sim.config.cameras[0]].transpose(1, 2, 0)

    def close(self) -> None:
        self.sim.close()
