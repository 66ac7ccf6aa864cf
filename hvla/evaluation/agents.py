"""What is evaluated: the scripted expert or a policy checkpoint, as picklable descriptions.

An agent is built inside the worker that steps its env (the expert reads that env's
simulation; a checkpoint is loaded once per worker), and acts one env step at a time:
a checkpoint's 8-action chunks run open-loop through :class:`~hvla.modules.ChunkedPolicy`
(the paper's execution), so an episode ends at its first successful step. (TorchRL's
``MultiAction.from_vla(stack_rewards=False)`` also stops a chunk at its first done and reports
that success, but its rollout keeps one observation per chunk: per-step execution keeps every
frame for the videos and the exact step count.)
"""

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase, Transform

from hvla.agents.expert import ExpertConfig, ExpertPolicy, expert_version
from hvla.devices import OnDevice, check_precision, resolve_device
from hvla.io import file_digest
from hvla.keys import CAMERAS, HEALTH_ESTIMATE_KEY
from hvla.modules import (
    ChunkedPolicy,
    HealthConditionedVLA,
    HealthEstimator,
    HealthEstimatorConfig,
    HealthLatch,
    HealthVLAConfig,
    weights_digest,
)
from hvla.modules.chunking import check_execution
from hvla.modules.policy import CONFIG_FILE
from hvla.modules.residual import BASE_ACTION_KEY, CHUNK_STEP_KEY, RESIDUAL_WEIGHTS_FILE, load_residual, make_residual_policy


class Agent(Protocol):
    """A policy under evaluation: its record name, what it observes, how a worker builds it."""

    name: str
    #: The cameras its policy reads (none: the env renders only for videos) and their size.
    cameras: tuple[str, ...]
    image_size: int
    #: Steps between the policy's looks at the cameras (its chunk length): the env renders only then.
    render_every: int

    def describe(self) -> str:
        """What the agent is, for people (kept in the run manifest beside its agent id)."""

    def identity(self) -> dict[str, Any]:
        """Everything about the agent that changes outcomes (JSON values): with the run's settings,
        it makes the agent id that keys its records."""

    def env_transforms(self) -> list[Transform]:
        """Transforms its policy needs in the env besides InitTracker (fresh ones each call: they keep state)."""

    def build(self, env: EnvBase) -> TensorDictModuleBase:
        """The per-step policy acting in ``env`` (an env with InitTracker), built in the worker."""


@dataclass(frozen=True)
class ExpertAgent:
    """The scripted expert with privileged state: the ceiling, health-aware or health-blind."""

    health_aware: bool = True
    #: The expert reads the simulation: no cameras, except for videos (at this size).
    cameras: tuple[str, ...] = field(init=False, compare=False, default=())
    image_size: int = field(init=False, compare=False, default=128)
    render_every: int = field(init=False, compare=False, default=1)

    @property
    def name(self) -> str:
        return "expert-aware" if self.health_aware else "expert-blind"

    def describe(self) -> str:
        return f"scripted expert (health_aware={self.health_aware})"

    def identity(self) -> dict[str, Any]:
        config = ExpertConfig(health_aware=self.health_aware)
        return {"agent": "expert", "config": asdict(config), "version": expert_version(config)}

    def env_transforms(self) -> list[Transform]:
        return []

    def build(self, env: EnvBase) -> TensorDictModuleBase:
        return ExpertPolicy(env, ExpertConfig(health_aware=self.health_aware))


@dataclass(frozen=True)
class CheckpointAgent:
    """A ``HealthConditionedVLA.save_pretrained`` directory; its config is read (and checked) at once.

    ``execute_steps`` actions of each chunk run before the next query (default: the whole chunk);
    with ``ensemble_decay`` the overlapping chunks' actions are averaged instead (temporal
    ensembling, :class:`~hvla.modules.ChunkedPolicy`).
    ``weights`` is the digest of the weights found then; a worker loads exactly those, and fails
    if the directory was re-saved meanwhile. The policy runs on ``device`` (resolved here, e.g.
    ``auto``) at ``precision`` through :class:`~hvla.devices.OnDevice`; the env stays on the CPU.
    With ``health_estimator`` (a ``HealthEstimator.save_pretrained`` directory) a health-conditioned
    checkpoint acts on the estimator's ``("observation", "health_estimate")`` instead of the true
    health; the estimator (on the CPU, every step) and its weights are part of the agent's identity.
    ``health_latch`` (confirm steps) holds each weakness the estimate shows for that many steps for
    the rest of the episode (:class:`~hvla.modules.HealthLatch`).
    """

    checkpoint: Path
    name: str = ""
    execute_steps: int | None = None
    device: str = "cpu"
    precision: str = "fp32"
    health_estimator: Path | None = None
    ensemble_decay: float | None = None
    health_latch: int | None = None
    image_size: int = field(init=False, compare=False)
    cameras: tuple[str, ...] = field(init=False, compare=False, default=CAMERAS)
    render_every: int = field(init=False, compare=False)
    weights: str = field(init=False)
    config: HealthVLAConfig = field(init=False, repr=False)
    estimator_weights: str | None = field(init=False, default=None)
    estimator_config: HealthEstimatorConfig | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        checkpoint = Path(self.checkpoint).resolve()
        config = _read_config(checkpoint, HealthVLAConfig, f"checkpoint {self.checkpoint}")
        object.__setattr__(self, "checkpoint", checkpoint)
        object.__setattr__(self, "name", self.name or checkpoint.name)
        object.__setattr__(self, "weights", weights_digest(checkpoint))
        object.__setattr__(self, "config", config)
        object.__setattr__(self, "image_size", config.backbone.image_size)
        if self.execute_steps is not None and not 1 <= self.execute_steps <= config.head.chunk_size:
            raise ValueError(
                f"checkpoint {self.checkpoint}: execute_steps must lie in 1..{config.head.chunk_size}, got {self.execute_steps}"
            )
        try:
            check_execution(self.execute_steps, self.ensemble_decay)
        except ValueError as err:
            raise ValueError(f"checkpoint {self.checkpoint}: {err}") from err
        object.__setattr__(self, "render_every", self.execute_steps or config.head.chunk_size)
        device = resolve_device(self.device, "device")
        check_precision(self.precision, device, "precision")
        object.__setattr__(self, "device", str(device))
        if self.health_estimator is not None:
            self._read_estimator()
        if self.health_latch is not None:
            if self.health_estimator is None:
                raise ValueError(f"checkpoint {self.checkpoint}: health_latch holds an estimate; give it a health estimator")
            if self.health_latch < 1:
                raise ValueError(f"checkpoint {self.checkpoint}: health_latch must be >= 1 steps, got {self.health_latch}")

    def _read_estimator(self) -> None:
        if not self.config.use_health:
            raise ValueError(f"checkpoint {self.checkpoint} is health-blind: it has no use for a health estimator")
        estimator = Path(self.health_estimator).resolve()
        config = _read_config(estimator, HealthEstimatorConfig, f"health estimator {self.health_estimator}")
        object.__setattr__(self, "health_estimator", estimator)
        object.__setattr__(self, "estimator_weights", weights_digest(estimator))
        object.__setattr__(self, "estimator_config", config)

    def describe(self) -> str:
        replanning = f", re-planning every {self.execute_steps} steps" if self.execute_steps else ""
        if self.ensemble_decay is not None:
            replanning += f", overlapping chunks averaged (decay {self.ensemble_decay:g})"
        estimating = f", health estimated by {self.health_estimator} (weights {self.estimator_weights})" if self.health_estimator else ""
        if self.health_latch is not None:
            estimating += f", each weakness held once seen for {self.health_latch} steps"
        return f"checkpoint {self.checkpoint} (weights {self.weights}) on {self.device} at {self.precision}{replanning}{estimating}"

    def identity(self) -> dict[str, Any]:
        """The weights, config and re-planning; the device type and precision too where they are not the CPU at
        fp32 (other kernels and bf16 change outcomes; records made on the CPU keep their ids)."""
        identity = {
            "agent": "checkpoint",
            "weights": self.weights,
            "config": self.config.to_dict(),
            "execute_steps": self.render_every,
        }
        device_type = torch.device(self.device).type
        if (device_type, self.precision) != ("cpu", "fp32"):
            identity.update(device=device_type, precision=self.precision)
        if self.ensemble_decay is not None:
            identity["ensemble_decay"] = self.ensemble_decay
        if self.health_estimator is not None:
            identity["health_estimator"] = {"weights": self.estimator_weights, "config": self.estimator_config.to_dict()}
        if self.health_latch is not None:
            identity["health_latch"] = self.health_latch
        return identity

    def env_transforms(self) -> list[Transform]:
        return [] if self.estimator_config is None else [HealthEstimator(self.estimator_config).env_transforms()]

    def build(self, env: EnvBase, **keys: Any) -> TensorDictModuleBase:
        """The checkpoint's chunks executed per step, acting on the estimator's health estimate when it has one;
        ``keys`` go to :class:`~hvla.modules.ChunkedPolicy` (e.g. ``action_key``)."""
        if self.health_estimator is None:
            policy = HealthConditionedVLA.from_pretrained(self.checkpoint, weights_digest=self.weights)
            return ChunkedPolicy(OnDevice(policy, self.device, self.precision), execute_steps=self.execute_steps, ensemble_decay=self.ensemble_decay, **keys)
        policy = HealthConditionedVLA.from_pretrained(self.checkpoint, weights_digest=self.weights, health_key=HEALTH_ESTIMATE_KEY)
        estimator = HealthEstimator.from_pretrained(self.health_estimator, weights_digest=self.estimator_weights)
        latch = [] if self.health_latch is None else [HealthLatch(self.health_latch)]
        return TensorDictSequential(
            estimator, *latch, ChunkedPolicy(OnDevice(policy, self.device, self.precision), execute_steps=self.execute_steps, ensemble_decay=self.ensemble_decay, **keys)
        )


@dataclass(frozen=True)
class ResidualAgent:
    """A checkpoint's chunks with a trained per-step residual on top (``hvla.modules.residual``), deterministic (u = loc).

    ``weights`` is the digest of the residual's weights found at construction.
    """

    base: CheckpointAgent
    residual: Path
    name: str = ""
    weights: str = field(init=False)

    def __post_init__(self) -> None:
        residual = Path(self.residual).resolve()
        weights = residual / RESIDUAL_WEIGHTS_FILE
        if not weights.is_file():
            raise FileNotFoundError(f"residual {self.residual}: no {RESIDUAL_WEIGHTS_FILE} (not a save_residual directory)")
        object.__setattr__(self, "residual", residual)
        object.__setattr__(self, "name", self.name or f"{self.base.name}+residual")
        object.__setattr__(self, "weights", file_digest(weights))

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.base.cameras

    @property
    def image_size(self) -> int:
        return self.base.image_size

    @property
    def render_every(self) -> int:
        return self.base.render_every

    def env_transforms(self) -> list[Transform]:
        return self.base.env_transforms()

    def describe(self) -> str:
        return f"{self.base.describe()} + residual {self.residual} (weights {self.weights})"

    def identity(self) -> dict[str, Any]:
        return {"agent": "residual", "base": self.base.identity(), "residual_weights": self.weights}

    def build(self, env: EnvBase) -> TensorDictModuleBase:
        chunks = self.base.build(env, action_key=BASE_ACTION_KEY, step_key=CHUNK_STEP_KEY)
        return make_residual_policy(chunks, load_residual(self.residual), explore=False)


def _read_config[Config](directory: Path, config_class: type[Config], what: str) -> Config:
    """The config a ``save_pretrained`` directory's ``config.json`` holds, read at once (the weights load in workers)."""
    manifest = directory / CONFIG_FILE
    if not manifest.is_file():
        raise FileNotFoundError(f"{what}: no {CONFIG_FILE} (not a save_pretrained directory)")
    try:
        return config_class.from_dict(json.loads(manifest.read_text())["config"])
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{what}: unreadable {CONFIG_FILE}: {err!r}") from err
    except ValueError as err:
        raise ValueError(f"{what}: {err}") from err


def parse_checkpoint(
    argument: str,
    execute_steps: int | None = None,
    device: str = "cpu",
    precision: str = "fp32",
    ensemble_decay: float | None = None,
) -> CheckpointAgent:
    """``NAME=PATH`` or ``PATH`` (named after its directory), as given to ``--checkpoint``."""
    name, sep, path = argument.partition("=")
    path = Path(path) if sep else Path(argument)
    return CheckpointAgent(path, name if sep else "", execute_steps, device, precision, ensemble_decay=ensemble_decay)


#: The ``--health`` source that gives a policy the true health.
TRUE_HEALTH = "truth"


def with_health_sources(agent: CheckpointAgent, sources: list[str], health_latch: int | None = None) -> list[CheckpointAgent]:
    """A health-conditioned checkpoint once per ``--health`` source: ``truth`` (as it is, its own name) or
    ``NAME=ESTIMATOR`` (acting on that estimator's estimate, held by a ``health_latch`` of that many
    confirm steps if given; named ``<agent>-<NAME>``); a health-blind one as it is."""
    if not agent.config.use_health:
        return [agent]
    agents = []
    for source in sources:
        if source == TRUE_HEALTH:
            agents.append(agent)
            continue
        name, sep, path = source.partition("=")
        if not (sep and name and path):
            raise ValueError(f"--health {source!r}: expected {TRUE_HEALTH} or NAME=ESTIMATOR_DIR")
        agents.append(dataclasses.replace(agent, name=f"{agent.name}-{name}", health_estimator=Path(path), health_latch=health_latch))
    return agents
