"""A per-step residual on a frozen chunk policy: the chunk is the plan, the residual closes the loop.

The frozen :class:`~hvla.modules.HealthConditionedVLA` plans an 8-step chunk from the cameras at
each chunk start (:class:`~hvla.modules.ChunkedPolicy` writes the chunk's current action at
``BASE_ACTION_KEY`` and its index in the chunk at ``CHUNK_STEP_KEY``). At every step the
residual reads low-dimensional inputs only (end-effector state, joint angles and velocities,
health, that base action and the step index) and adds a bounded correction::

    action = clip(base + scale * gate * clip(u, -1, 1), -1, 1),   u ~ N(loc, std)

``scale`` (default 0.3, in the env's [-1, 1] action units per dimension) bounds how far the
residual can move an action; ``gate`` is 1, or with ``gate_healthy`` 0 for a fully healthy arm
(then the healthy arm acts exactly as the BC policy). With ``tanh`` (the off-policy residual, SAC)
u is a tanh-squashed Gaussian, ``u = tanh(loc + std * eps)``, bounded without clipping. The last
layer of ``loc`` starts at zero, so the deterministic residual policy (u = loc, or tanh(loc)) is
the BC policy exactly until training moves it.

- :class:`ResidualActor` / :func:`make_residual_actor`: the actor (``ClipPPOLoss``'s, reading
  the stored inputs) over ``RESIDUAL_SAMPLE_KEY``.
- :class:`ResidualCritic`: V(proprioception, health, privileged state, task), an asymmetric critic (PPO).
- :class:`ResidualQCritic` / :func:`make_residual_qvalue`: Q(the actor's inputs, privileged state, task, u), SAC's.
- :func:`residual_chunk_policy`: the frozen policy as the residual env's chunk policy
  (:class:`TaskInstruction` gives it the instruction that env leaves out).
- :func:`make_residual_policy`: chunk policy -> residual -> executed ``"action"`` (sampling or
  deterministic), the collector's and the evaluation's per-step policy.
- :func:`save_residual` / :func:`load_residual`: a residual directory (config JSON + safetensors).
"""

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.modules import IndependentNormal, TanhNormal

from hvla.envs.arm_env import instruction_entry
from hvla.envs.refine import PRIVILEGED_STATE_DIM, PRIVILEGED_STATE_KEY
from hvla.envs.tasks import NUM_TASKS, TASKS
from hvla.health import NUM_JOINTS
from hvla.keys import (
    ACTION_DIM,
    ACTION_KEY,
    CHUNK_SIZE,
    HEALTH_KEY,
    INSTRUCTION_KEY,
    JOINT_POS_KEY,
    JOINT_VEL_KEY,
    STATE_DIM,
    STATE_KEY,
)
from hvla.modules.chunking import ChunkedPolicy

#: The frozen chunk policy's action for this step (env units) and its index within the chunk (int64).
BASE_ACTION_KEY = ("residual", "base_action")
CHUNK_STEP_KEY = ("residual", "chunk_step")
RESIDUAL_LOC_KEY = ("residual", "loc")
RESIDUAL_SCALE_KEY = ("residual", "scale")
#: The residual's sample u (before clipping and scaling) and its log-prob.
RESIDUAL_SAMPLE_KEY = ("residual", "sample")
RESIDUAL_LOG_PROB_KEY = ("residual", "sample_log_prob")
RESIDUAL_VALUE_KEY = "state_value"
RESIDUAL_QVALUE_KEY = "state_action_value"
#: What the actor reads (the critic reads these too, then the privileged state and the task).
RESIDUAL_INPUT_KEYS = [STATE_KEY, JOINT_POS_KEY, JOINT_VEL_KEY, HEALTH_KEY, BASE_ACTION_KEY, CHUNK_STEP_KEY]
RESIDUAL_CONFIG_FILE = "residual.json"
RESIDUAL_WEIGHTS_FILE = "residual.safetensors"


@dataclass(frozen=True)
class ResidualSpec:
    """The residual's shape and bounds (saved beside its weights)."""

    # Hidden width of the actor's MLP.
    hidden_dim: int = 256
    # Largest correction per action dimension, in env action units ([-1, 1]).
    scale: float = 0.3
    # Zero correction for a fully healthy arm (the healthy arm then acts as the BC policy exactly).
    gate_healthy: bool = False
    # Initial std of u (the correction's std is scale * init_std at first).
    init_std: float = 0.3
    # The chunk policy's chunk length (the size of the step index's one-hot).
    chunk_size: int = CHUNK_SIZE
    # u is a tanh-squashed Gaussian (SAC's bounded actions) instead of a Gaussian clipped to [-1, 1] (PPO's).
    tanh: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.scale <= 2:
            raise ValueError(f"residual scale must lie in (0, 2] (env action units), got {self.scale}")
        if self.hidden_dim < 1 or self.chunk_size < 1 or self.init_std <= 0:
            raise ValueError(f"residual hidden_dim and chunk_size must be >= 1 and init_std > 0, got {self}")


RESIDUAL_INPUT_DIM = STATE_DIM + 3 * NUM_JOINTS + ACTION_DIM


def residual_features(
    state: torch.Tensor,
    joint_pos: torch.Tensor,
    joint_vel: torch.Tensor,
    health: torch.Tensor,
    base_action: torch.Tensor,
    chunk_step: torch.Tensor,
    chunk_size: int,
) -> torch.Tensor:
    """The actor's inputs as one vector: joint velocities squashed (they spike), the step index one-hot."""
    step = nn.functional.one_hot(chunk_step.long().clamp(0, chunk_size - 1), chunk_size).to(state.dtype)
    return torch.cat([state, joint_pos, torch.tanh(joint_vel), health, base_action, step], dim=-1)


def _mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    """Two hidden layers with LayerNorm (stable under the non-stationary targets of RL)."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.LayerNorm(hidden_dim),
        nn.Tanh(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.LayerNorm(hidden_dim),
        nn.Tanh(),
        nn.Linear(hidden_dim, out_dim),
    )


class ResidualActor(nn.Module):
    """(actor inputs) -> (loc [.., 7], scale [.., 7]) of u; loc's last layer zero-initialised, std learned per dimension."""

    def __init__(self, spec: ResidualSpec = ResidualSpec()) -> None:
        super().__init__()
        self.spec = spec
        self.mlp = _mlp(RESIDUAL_INPUT_DIM + spec.chunk_size, spec.hidden_dim, ACTION_DIM)
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), math.log(spec.init_std)))

    def forward(self, state, joint_pos, joint_vel, health, base_action, chunk_step) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.mlp(residual_features(state, joint_pos, joint_vel, health, base_action, chunk_step, self.spec.chunk_size))
        return loc, self.log_std.exp().expand_as(loc)


class DeterministicResidual(nn.Module):
    """(actor inputs) -> the deterministic u: loc, or tanh(loc) for a tanh-squashed actor (what evaluation executes)."""

    def __init__(self, actor: ResidualActor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        loc, _ = self.actor(*inputs)
        return loc.tanh() if self.actor.spec.tanh else loc


class ResidualCritic(nn.Module):
    """V(eef state, joints, health, privileged state, task one-hot): an asymmetric critic (training only).

    It reads only what the env reports at every step (also after the last one, for GAE's
    bootstrap), so not the base action, and it sees the objects' positions and the episode progress.
    """

    def __init__(self, hidden_dim: int = 256) -> None:
        super().__init__()
        self.mlp = _mlp(STATE_DIM + 3 * NUM_JOINTS + PRIVILEGED_STATE_DIM + NUM_TASKS, hidden_dim, 1)

    def forward(self, state, joint_pos, joint_vel, health, privileged, task_id) -> torch.Tensor:
        task = nn.functional.one_hot(task_id.long(), NUM_TASKS).to(state.dtype)
        return self.mlp(torch.cat([state, joint_pos, torch.tanh(joint_vel), health, privileged, task], dim=-1))


CRITIC_INPUT_KEYS = [STATE_KEY, JOINT_POS_KEY, JOINT_VEL_KEY, HEALTH_KEY, PRIVILEGED_STATE_KEY, "task_id"]
QVALUE_INPUT_KEYS = [*RESIDUAL_INPUT_KEYS, PRIVILEGED_STATE_KEY, "task_id", RESIDUAL_SAMPLE_KEY]


class ResidualQCritic(nn.Module):
    """Q(actor inputs, privileged state, task one-hot, u): SAC's asymmetric critic, LayerNorm MLP (training only).

    Unlike :class:`ResidualCritic` it reads the base action and step index: with the residual u
    they make the executed action, which Q must score.
    """

    def __init__(self, hidden_dim: int = 256, chunk_size: int = CHUNK_SIZE) -> None:
        super().__init__()
        self.chunk_size = chunk_size
        self.mlp = _mlp(RESIDUAL_INPUT_DIM + chunk_size + PRIVILEGED_STATE_DIM + NUM_TASKS + ACTION_DIM, hidden_dim, 1)

    def forward(self, state, joint_pos, joint_vel, health, base_action, chunk_step, privileged, task_id, sample) -> torch.Tensor:
        features = residual_features(state, joint_pos, joint_vel, health, base_action, chunk_step, self.chunk_size)
        task = nn.functional.one_hot(task_id.long(), NUM_TASKS).to(state.dtype)
        return self.mlp(torch.cat([features, privileged, task, sample], dim=-1))


def make_residual_qvalue(critic: ResidualQCritic) -> TensorDictModule:
    """``critic`` reading ``QVALUE_INPUT_KEYS`` into ``RESIDUAL_QVALUE_KEY`` (``SACLoss``'s qvalue network)."""
    return TensorDictModule(critic, in_keys=QVALUE_INPUT_KEYS, out_keys=[RESIDUAL_QVALUE_KEY])


class ApplyResidual(nn.Module):
    """(base action, u, health) -> the executed action, clip(base + scale * gate * clip(u, -1, 1), -1, 1)."""

    def __init__(self, spec: ResidualSpec) -> None:
        super().__init__()
        self.scale, self.gate_healthy = spec.scale, spec.gate_healthy

    def forward(self, base_action: torch.Tensor, sample: torch.Tensor, health: torch.Tensor) -> torch.Tensor:
        correction = self.scale * sample.clamp(-1.0, 1.0)
        if self.gate_healthy:
            correction = correction * (health < 1.0).any(-1, keepdim=True).to(correction.dtype)
        return (base_action + correction).clamp(-1.0, 1.0)


def make_residual_actor(actor: ResidualActor) -> ProbabilisticTensorDictSequential:
    """``actor`` -> a sample u at ``RESIDUAL_SAMPLE_KEY`` with its log-prob: ``IndependentNormal`` (``ClipPPOLoss``'s
    actor), or with ``spec.tanh`` a ``TanhNormal`` on [-1, 1] (``SACLoss``'s)."""
    distribution = (
        {"distribution_class": TanhNormal, "distribution_kwargs": {"low": -1.0, "high": 1.0}}
        if actor.spec.tanh
        else {"distribution_class": IndependentNormal}
    )
    return ProbabilisticTensorDictSequential(
        TensorDictModule(actor, in_keys=RESIDUAL_INPUT_KEYS, out_keys=[RESIDUAL_LOC_KEY, RESIDUAL_SCALE_KEY]),
        ProbabilisticTensorDictModule(
            in_keys={"loc": RESIDUAL_LOC_KEY, "scale": RESIDUAL_SCALE_KEY},
            out_keys=[RESIDUAL_SAMPLE_KEY],
            return_log_prob=True,
            log_prob_key=RESIDUAL_LOG_PROB_KEY,
            **distribution,
        ),
    )


class TaskInstruction(TensorDictModuleBase):
    """Writes each row's language instruction, looked up from its ``task_id`` in ``instructions``
    (default: our suite's), for a policy on an env that leaves the strings out of its steps."""

    def __init__(self, instructions: Sequence[str] = tuple(task.instruction for task in TASKS)) -> None:
        super().__init__()
        self.instructions = tuple(instructions)
        self.in_keys, self.out_keys = ["task_id"], [INSTRUCTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        task_ids = tensordict.get("task_id").reshape(-1).tolist()
        unknown = sorted({task for task in task_ids if not 0 <= task < len(self.instructions)})
        if unknown:
            raise ValueError(f"task_id {unknown} has no instruction (tasks 0..{len(self.instructions) - 1})")
        texts = [self.instructions[task] for task in task_ids]
        return tensordict.set(INSTRUCTION_KEY, instruction_entry(texts, tensordict.batch_size, tensordict.device))


def residual_chunk_policy(policy: TensorDictModuleBase) -> ChunkedPolicy:
    """``policy`` planning chunks on the residual env (``hvla.envs.refine.make_residual_env``): it reads
    the instruction from ``task_id`` where it plans, writes ``BASE_ACTION_KEY`` and ``CHUNK_STEP_KEY``."""
    return ChunkedPolicy(TensorDictSequential(TaskInstruction(), policy), action_key=BASE_ACTION_KEY, step_key=CHUNK_STEP_KEY)


def make_residual_policy(chunk_policy: TensorDictModuleBase, actor: ResidualActor, explore: bool) -> TensorDictSequential:
    """The per-step policy: ``chunk_policy`` (a ``ChunkedPolicy`` writing ``BASE_ACTION_KEY`` and ``CHUNK_STEP_KEY``),
    then the residual, then the executed ``"action"``.

    ``explore`` samples u (and records its log-prob, for PPO); otherwise u is the deterministic one
    (:class:`DeterministicResidual`).
    """
    residual = (
        make_residual_actor(actor)
        if explore
        else TensorDictModule(DeterministicResidual(actor), in_keys=RESIDUAL_INPUT_KEYS, out_keys=[RESIDUAL_SAMPLE_KEY])
    )
    apply = TensorDictModule(
        ApplyResidual(actor.spec), in_keys=[BASE_ACTION_KEY, RESIDUAL_SAMPLE_KEY, HEALTH_KEY], out_keys=[ACTION_KEY]
    )
    return TensorDictSequential(chunk_policy, residual, apply)


def save_residual(actor: ResidualActor, directory: str | Path) -> Path:
    """Write ``actor``'s spec and weights into ``directory`` (what :func:`load_residual` and evaluation read)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / RESIDUAL_CONFIG_FILE).write_text(json.dumps(asdict(actor.spec), indent=2))
    save_file({k: v.detach().contiguous().cpu() for k, v in actor.state_dict().items()}, directory / RESIDUAL_WEIGHTS_FILE)
    return directory


def load_residual(directory: str | Path) -> ResidualActor:
    """The residual actor saved by :func:`save_residual` in ``directory``."""
    directory = Path(directory)
    config = directory / RESIDUAL_CONFIG_FILE
    if not config.is_file():
        raise FileNotFoundError(f"residual {directory}: no {RESIDUAL_CONFIG_FILE} (not a save_residual directory)")
    actor = ResidualActor(ResidualSpec(**json.loads(config.read_text())))
    actor.load_state_dict(load_file(directory / RESIDUAL_WEIGHTS_FILE))
    return actor
