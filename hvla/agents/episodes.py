"""Play episodes of the degraded arm with the scripted expert or a policy checkpoint.

The runner factories are picklable recipes: calling one (inside a worker process) builds its env
and agent and returns a function ``start -> [T] rollout`` that plays the episode ``start``
describes (task, init state, health) until success or the episode limit. :func:`play_job` is
what an executor (``hvla.evaluation.executors``) ships to its workers: it plays one
:class:`EpisodeJob` with the runner its factory built in that process, built once per process.
"""

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Compose, InitTracker, TransformedEnv

from hvla.agents.expert import ExpertConfig, ExpertPolicy
from hvla.data.features import EXECUTED_ACTION_KEY, SOURCE_KEY, Source
from hvla.devices import OnDevice
from hvla.envs import MAX_EPISODE_STEPS, DegradedArmEnv, EnvBackend, ExecutionNoise, FailureOnset, proprio_window
from hvla.keys import ACTION_KEY, CAMERAS, CHUNK_SIZE, HEALTH_ESTIMATE_KEY, HEALTH_KEY
from hvla.modules import ChunkedPolicy, HealthConditionedVLA, HealthEstimator


class EpisodeStart(Protocol):
    """Where an episode starts: ``hvla.data.collection.EpisodeSpec`` and ``hvla.evaluation.EvalEpisode`` are ones."""

    task_id: int
    init_state_id: int
    health: tuple[float, ...]


def play(env: DegradedArmEnv | TransformedEnv, policy, start: EpisodeStart, max_steps: int = MAX_EPISODE_STEPS) -> TensorDictBase:
    """Reset ``env`` to ``start`` and roll ``policy`` out until done.

    A start with an ``onset_step`` (``hvla.data.collection.EpisodeSpec``) runs healthy until that
    step and under ``start.health`` from it on (a ``FailureOnset`` over ``env`` for this episode).
    """
    onset = getattr(start, "onset_step", None)
    if onset is not None:
        env = TransformedEnv(env, FailureOnset(after=start.health, onset_step=onset))
    reset = TensorDict(
        task_id=torch.tensor(start.task_id),
        init_state_id=torch.tensor(start.init_state_id),
        health=torch.tensor(start.health, dtype=torch.float32),
    )
    with torch.no_grad():
        return env.rollout(max_steps, policy, tensordict=env.reset(reset), auto_reset=False)


@dataclass(frozen=True)
class ExpertEpisodes:
    """Episodes of the scripted expert (health-aware unless ``health_aware=False``).

    A start with an ``execution_noise`` (``hvla.data.collection.EpisodeSpec``) is played with that
    DART noise on the executed actions, seeded by the spec; the rollout's actions stay the expert's.
    """

    health_aware: bool = True
    image_size: int = 128
    cameras: tuple[str, ...] = CAMERAS
    backend: EnvBackend = EnvBackend()

    def __call__(self):
        env = self.backend.make_env(image_size=self.image_size, cameras=self.cameras)
        # Clean episodes step the env itself: a TransformedEnv costs ~0.4-0.6 ms per step here.
        noise = ExecutionNoise()
        noisy_env = TransformedEnv(env, noise)
        policy = ExpertPolicy(env, ExpertConfig(health_aware=self.health_aware))

        def run(start: EpisodeStart) -> TensorDictBase:
            std = getattr(start, "execution_noise", 0.0)
            if std == 0:
                return play(env, policy, start)
            noise.start_episode(std, start.seed)
            return play(noisy_env, policy, start)

        return run


@dataclass(frozen=True)
class PolicyEpisodes:
    """Episodes of a ``HealthConditionedVLA`` checkpoint, its chunks executed open-loop; the policy
    runs on ``device`` at ``precision`` (``hvla.devices.OnDevice``), the env on the CPU."""

    checkpoint: Path
    image_size: int = 128
    backend: EnvBackend = EnvBackend()
    device: str = "cpu"
    precision: str = "fp32"

    def __call__(self):
        torch.set_num_threads(1)
        env = TransformedEnv(self.backend.make_env(image_size=self.image_size), InitTracker())
        policy = ChunkedPolicy(_load_on_device(self.checkpoint, self.device, self.precision))
        return lambda start: play(env, policy, start)


def _load_on_device(checkpoint: Path, device: str, precision: str) -> OnDevice:
    return OnDevice(HealthConditionedVLA.from_pretrained(checkpoint).eval(), device, precision)


@dataclass(frozen=True)
class PolicyFirstEpisodes:
    """The checkpoint plays each episode; where it fails, the expert's episode of the same start
    replaces it (the rollout says which at ``SOURCE_KEY``); ``fallback`` (an episode factory,
    e.g. :class:`ExpertLabelledEpisodes` for DAgger labels only where the policy fails, or a
    health-blind ``ExpertEpisodes``) replaces the health-aware expert's demonstration.

    Fine-tuning data made this way demonstrates a change of behaviour only where the policy
    needs one and shows the policy's own behaviour where that already succeeds, so fitting it
    does not trade working cells for the expert's different way of solving them.
    """

    checkpoint: Path
    image_size: int = 128
    backend: EnvBackend = EnvBackend()
    fallback: Callable[[], Callable[[EpisodeStart], TensorDictBase]] | None = None
    device: str = "cpu"
    precision: str = "fp32"

    def __call__(self):
        play_policy = PolicyEpisodes(self.checkpoint, self.image_size, self.backend, self.device, self.precision)()
        fallback = self.fallback or ExpertEpisodes(image_size=self.image_size, backend=self.backend)
        play_fallback = fallback()

        def run(start: EpisodeStart) -> TensorDictBase:
            rollout = play_policy(start)
            if rollout["next", "success"].any():
                return rollout.set(SOURCE_KEY, torch.full(rollout.batch_size, int(Source.POLICY)))
            rollout = play_fallback(start)
            if SOURCE_KEY not in rollout.keys():
                rollout.set(SOURCE_KEY, torch.full(rollout.batch_size, int(Source.SCRIPTED)))
            return rollout

        return run


@dataclass(frozen=True)
class ProprioEpisodes:
    """Episodes whose every frame carries the proprioception window (``hvla.envs.proprio_window``) a health
    estimator reads: played by the expert, or by a checkpoint when ``checkpoint`` is given (told the true
    health, or acting on the estimate of ``health_estimator``), with a start's ``execution_noise`` on the
    executed actions (the window holds those), no cameras for the expert. The data of ``recipes/train_estimator.py``."""

    window: int
    checkpoint: Path | None = None
    backend: EnvBackend = EnvBackend()
    health_estimator: Path | None = None

    def __call__(self):
        torch.set_num_threads(1)
        cameras, image_size = (), 128
        if self.checkpoint is not None:
            health_key = HEALTH_KEY if self.health_estimator is None else HEALTH_ESTIMATE_KEY
            model = HealthConditionedVLA.from_pretrained(self.checkpoint, health_key=health_key)
            cameras, image_size = CAMERAS, model.config.backbone.image_size
        base = self.backend.make_env(cameras=cameras, image_size=image_size, render_every=1 if not cameras else CHUNK_SIZE)
        noise = ExecutionNoise()
        env = TransformedEnv(base, Compose(proprio_window(self.window), noise, InitTracker()))
        if self.checkpoint is None:
            policy = ExpertPolicy(env)
        elif self.health_estimator is None:
            policy = ChunkedPolicy(model)
        else:
            policy = TensorDictSequential(HealthEstimator.from_pretrained(self.health_estimator), ChunkedPolicy(model))

        def run(start: EpisodeStart) -> TensorDictBase:
            noise.start_episode(getattr(start, "execution_noise", 0.0), getattr(start, "seed", 0))
            return play(env, policy, start)

        return run


#: Where the driver puts the expert's label during the rollout (moved to ``action`` afterwards).
EXPERT_ACTION_KEY = "expert_action"


@dataclass(frozen=True)
class ExpertLabelledEpisodes:
    """DAgger data: the checkpoint drives and the scripted expert labels every frame.

    The episode runs chunk by chunk (the policy's 8 steps); each chunk is executed from the
    policy or, with probability ``expert_share`` (DAgger's beta, drawn per chunk from the start's
    seed), from the expert, which keeps the episode near the expert's plan, where its labels
    make sense. Every frame's ``action`` is the expert's (the executed one stays at
    ``EXECUTED_ACTION_KEY``), so fitting the data teaches corrections from the states the policy
    itself reaches, which plain demonstrations never show.
    """

    checkpoint: Path
    expert_share: float = 0.5
    health_aware: bool = True
    image_size: int = 128
    backend: EnvBackend = EnvBackend()
    device: str = "cpu"
    precision: str = "fp32"

    def __post_init__(self) -> None:
        if not 0.0 <= self.expert_share <= 1.0:
            raise ValueError(f"expert_share is a probability, got {self.expert_share}")

    def __call__(self):
        torch.set_num_threads(1)
        env = TransformedEnv(self.backend.make_env(image_size=self.image_size), InitTracker())
        model = _load_on_device(self.checkpoint, self.device, self.precision)
        driver = _LabelledDriver(
            ChunkedPolicy(model), ExpertPolicy(env, ExpertConfig(health_aware=self.health_aware)),
            model.module.config.head.chunk_size, self.expert_share,
        )

        def run(start: EpisodeStart) -> TensorDictBase:
            driver.rng = np.random.default_rng(start.seed)
            rollout = play(env, driver, start)
            executed = rollout[ACTION_KEY]
            rollout.set(ACTION_KEY, rollout[EXPERT_ACTION_KEY])
            rollout.set(EXECUTED_ACTION_KEY, executed)
            rollout.set(SOURCE_KEY, torch.full(rollout.batch_size, int(Source.EXPERT_LABELLED)))
            return rollout.exclude(EXPERT_ACTION_KEY)

        return run


class _LabelledDriver(TensorDictModuleBase):
    """Per step: the expert's action (its label) and the policy's; executes one of them per chunk."""

    in_keys: list = []
    out_keys: list = [ACTION_KEY, EXPERT_ACTION_KEY]

    def __init__(self, policy: ChunkedPolicy, expert: ExpertPolicy, chunk_size: int, expert_share: float) -> None:
        super().__init__()
        self.policy, self.expert = policy, expert
        self.chunk_size, self.expert_share = chunk_size, expert_share
        self.rng = np.random.default_rng(0)
        self._expert_drives = False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Both advance every step: the expert its waypoints, the policy its chunk.
        label = self.expert(tensordict).get(ACTION_KEY).clone()
        executed = self.policy(tensordict).get(ACTION_KEY)
        if self.expert.env.elapsed_steps % self.chunk_size == 0:
            self._expert_drives = bool(self.rng.random() < self.expert_share)
        tensordict.set(EXPERT_ACTION_KEY, label)
        tensordict.set(ACTION_KEY, label.clone() if self._expert_drives else executed)
        return tensordict


# -- running episodes in workers ------------------------------------------------------------
#: Builds, inside a worker, the function that plays one episode and returns its [T] rollout.
EpisodeRunnerFactory = Callable[[], Callable[[EpisodeStart], TensorDictBase]]


@dataclass(frozen=True)
class EpisodeJob:
    """One episode for a worker: ``start`` played by the runner ``factory`` builds."""

    factory: EpisodeRunnerFactory
    start: EpisodeStart


_built: tuple[EpisodeRunnerFactory, Callable[[EpisodeStart], TensorDictBase]] | None = None


def play_job(job: EpisodeJob) -> TensorDictBase:
    """Play ``job`` in this process, reusing the runner of the previous job when its factory is equal."""
    global _built
    if _built is None or _built[0] != job.factory:
        _built = None  # drop the old env before building the next
        _built = (job.factory, job.factory())
    return _built[1](job.start)


def forget_built_runner() -> None:
    """Drop this process's runner (and its env): an in-process collection calls it when done."""
    global _built
    _built = None
