"""``DegradedArmEnv``: the degraded 7-DoF arm as a TorchRL ``EnvBase`` in the canonical VLA schema.

Two simulation backends behind the same keys and health semantics: ``"mujoco"`` (our
LIBERO-Spatial-like suite, :class:`~hvla.envs.sim.ArmSim`, the fast default) and ``"libero"``
(the real LIBERO-Spatial, :class:`~hvla.envs.libero.LiberoSim`, an optional extra).

Keys (batch_size ``[]``; batch several with ``ParallelEnv`` / ``SerialEnv``):

- outputs: ``("observation", "image", <camera>)`` uint8 [3, H, W], ``("observation", "state")`` [8],
  ``("observation", "health")`` [7] (the health in force), ``"language_instruction"``
  (NonTensorData), ``"success"`` [1], reward [1] (1.0 on success), done / terminated (success) /
  truncated (episode limit or physics blow-up) [1];
- input: ``"action"`` [7] in [-1, 1] (eef delta position, eef delta axis-angle, gripper -1 open / +1 close);
- episode keys ``"task_id"``, ``"init_state_id"`` (int64) and ``"health"`` [7], TorchRL state
  that is also observed (the pattern of TorchRL's ``PendulumEnv``): given in the reset
  TensorDict they pick the episode (otherwise the constructor's ``task_id`` or a random task, a
  random init state, the constructor's ``health``); every output echoes the values in force, so
  they travel with the trajectory. ``"health"`` is read again at every step, so a transform
  (see :mod:`hvla.envs.health_transforms`) can change it mid-episode.
"""

import argparse
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from hvla.envs.sim import ArmSim, SimConfig, Simulation
from hvla.health import NUM_JOINTS, validate_health
from hvla.keys import ACTION_DIM, CAMERAS, INSTRUCTION_KEY, STATE_DIM, image_key

#: LIBERO-Spatial's episode limit.
MAX_EPISODE_STEPS = 220
HEALTH_COMMAND_KEY = "health"
ENV_BACKENDS = ("mujoco", "libero")


def make_simulation(backend: str, image_size: int, cameras: tuple[str, ...], **options) -> Simulation:
    """The simulation of ``backend``; ``options`` are fields of its config (:class:`SimConfig` or ``LiberoConfig``)."""
    if backend == "mujoco":
        return ArmSim(SimConfig(image_size=image_size, cameras=cameras, **options))
    if backend == "libero":
        from hvla.envs.libero import LiberoConfig, LiberoSim

        return LiberoSim(LiberoConfig(image_size=image_size, cameras=cameras, **options))
    raise ValueError(f"unknown env backend {backend!r}; available: {ENV_BACKENDS}")


@dataclass(frozen=True)
class EnvBackend:
    """A simulation backend and its options as a small picklable value (what worker processes get).

    ``EnvBackend("libero", fast_render=True).make_env(cameras=())`` builds a ``DegradedArmEnv``.
    """

    name: str = "mujoco"
    #: LIBERO only: shadows, reflections, skybox and multisampling off (our suite renders so always).
    fast_render: bool = False

    def __post_init__(self) -> None:
        if self.name not in ENV_BACKENDS:
            raise ValueError(f"unknown env backend {self.name!r}; available: {ENV_BACKENDS}")
        if self.fast_render and self.name != "libero":
            raise ValueError("fast_render is a LIBERO option (our suite always renders without shadows)")

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        """``--backend`` and ``--fast-render``, for recipes; read back with :meth:`from_args`."""
        parser.add_argument("--backend", choices=ENV_BACKENDS, default="mujoco", help="simulator: ours or LIBERO")
        parser.add_argument("--fast-render", action="store_true", help="LIBERO: no shadows/reflections/skybox/MSAA")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "EnvBackend":
        return cls(args.backend, args.fast_render)

    def make_env(self, **env_kwargs: Any) -> "DegradedArmEnv":
        options = {"fast_render": True} if self.fast_render else {}
        return DegradedArmEnv(backend=self.name, **options, **env_kwargs)


class DegradedArmEnv(EnvBase):
    """The arm on one of ten LIBERO-Spatial-like tasks, with per-joint health (see module docstring)."""

    batch_locked = True

    def __init__(
        self,
        task_id: int | None = None,
        *,
        backend: str = "mujoco",
        image_size: int = 128,
        cameras: tuple[str, ...] = CAMERAS,
        health: np.ndarray | None = None,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        render_every: int = 1,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        **backend_options,
    ) -> None:
        """``render_every = k`` renders the cameras at reset and every k-th step and repeats the last
        frames in between: for a policy that looks only when it re-plans its k-step chunk
        (rendering is most of a step's cost). Keep 1 to record data or videos. ``backend_options``
        go to the backend's config (e.g. ``physics_steps_per_control`` for ``"mujoco"``,
        ``fast_render`` or ``hard_reset`` for ``"libero"``)."""
        super().__init__(device=device, batch_size=torch.Size([]))
        if render_every < 1:
            raise ValueError(f"render_every must be >= 1, got {render_every}")
        self.render_every = int(render_every)
        self._images: dict[str, torch.Tensor] = {}
        self.backend = backend
        self.sim = make_simulation(backend, image_size, tuple(cameras), **backend_options)
        if task_id is not None and not 0 <= task_id < self.sim.num_tasks:
            self.sim.close()
            raise ValueError(f"task_id must be in 0..{self.sim.num_tasks - 1} or None (random), got {task_id}")
        self.task_id = task_id
        self.max_episode_steps = int(max_episode_steps)
        self.default_health = validate_health(np.ones(NUM_JOINTS) if health is None else health)
        self._elapsed = 0
        self._instruction = NonTensorData(self.sim.instruction_of(0))
        self._episode = (0, 0)
        self._rng = np.random.default_rng(seed)
        self._make_specs(image_size, tuple(cameras))

    def _make_specs(self, image_size: int, cameras: tuple[str, ...]) -> None:
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.observation_spec = Composite(
            observation=Composite(
                image=Composite(
                    {camera: Bounded(0, 255, (3, image_size, image_size), dtype=torch.uint8) for camera in cameras}
                ),
                state=Unbounded((STATE_DIM,), dtype=torch.float32),
                health=Bounded(0.0, 1.0, (NUM_JOINTS,), dtype=torch.float32),
            ),
            language_instruction=NonTensor(shape=(), example_data=self.sim.instruction_of(0)),
            success=flag.clone(),
            **self._episode_specs(),
        )
        if not cameras:
            del self.observation_spec["observation", "image"]
        self.state_spec = Composite(self._episode_specs())
        self.action_spec = Bounded(-1.0, 1.0, (ACTION_DIM,), dtype=torch.float32)
        self.reward_spec = Bounded(0.0, 1.0, (1,), dtype=torch.float32)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone())

    def _episode_specs(self) -> dict:
        return {
            HEALTH_COMMAND_KEY: Bounded(0.0, 1.0, (NUM_JOINTS,), dtype=torch.float32),
            "task_id": Bounded(0, self.sim.num_tasks - 1, (), dtype=torch.int64),
            "init_state_id": Bounded(0, self.sim.init_states_per_task - 1, (), dtype=torch.int64),
        }

    # -- EnvBase hooks ------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        task_id = self._option(tensordict, "task_id")
        if task_id is None:
            task_id = self.task_id if self.task_id is not None else int(self._rng.integers(self.sim.num_tasks))
        init_state_id = self._option(tensordict, "init_state_id")
        if init_state_id is None:
            init_state_id = int(self._rng.integers(self.sim.init_states_per_task))
        health = self._health_command(tensordict)
        self.sim.reset(int(task_id), int(init_state_id), self.default_health if health is None else health)
        self._instruction = NonTensorData(self.sim.instruction)
        self._episode = (int(task_id), int(init_state_id))
        self._elapsed = 0
        out = self._observation(success=False)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        health = self._health_command(tensordict)
        if health is not None and not np.array_equal(health, self.sim.health):
            self.sim.set_health(health)
        action = tensordict.get("action")
        if not torch.isfinite(action).all():
            raise ValueError(f"action must be finite, got {action.tolist()}")
        physics_ok = self.sim.step(action.detach().cpu().numpy())
        self._elapsed += 1
        success = physics_ok and self.sim.success()
        truncated = not success and (not physics_ok or self._elapsed >= self.max_episode_steps)
        out = self._observation(success)
        out["reward"] = torch.tensor([float(success)])
        out["terminated"] = torch.tensor([success])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([success or truncated])
        return out

    @property
    def elapsed_steps(self) -> int:
        """Steps taken in the current episode (0 right after a reset)."""
        return self._elapsed

    # -- helpers ------------------------------------------------------------------------------
    @staticmethod
    def _option(tensordict: TensorDictBase | None, key: str) -> int | None:
        if tensordict is None or key not in tensordict.keys():
            return None
        return int(tensordict.get(key))

    @staticmethod
    def _health_command(tensordict: TensorDictBase | None) -> np.ndarray | None:
        if tensordict is None or HEALTH_COMMAND_KEY not in tensordict.keys():
            return None
        return validate_health(tensordict.get(HEALTH_COMMAND_KEY).detach().cpu().numpy())

    def _observation(self, success: bool) -> TensorDict:
        health = torch.as_tensor(self.sim.health, dtype=torch.float32)
        out = TensorDict(
            {
                "observation": {"state": torch.from_numpy(self.sim.state()), "health": health},
                INSTRUCTION_KEY: self._instruction,
                "success": torch.tensor([success]),
                HEALTH_COMMAND_KEY: health.clone(),
                "task_id": torch.tensor(self._episode[0]),
                "init_state_id": torch.tensor(self._episode[1]),
            }
        )
        if self._elapsed % self.render_every == 0:
            self._images = {camera: torch.from_numpy(image) for camera, image in self.sim.images().items()}
        for camera, image in self._images.items():
            out[image_key(camera)] = image
        return out

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.sim.close()
        super().close(raise_if_closed=raise_if_closed)
