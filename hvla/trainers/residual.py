"""Residual PPO: a per-step residual (``hvla.modules.residual``) on a frozen chunk policy, trained on-policy; and the
settings and loop every residual algorithm shares (residual SAC: :mod:`hvla.trainers.residual_sac`).

:func:`train_residual` is PPO: a torchrl ``Collector`` on one batched env
(:func:`~hvla.envs.refine.make_residual_env`, ``num_envs`` arms in this process, random health
per episode), or with ``collector_workers > 1`` torchrl's multi-process (or Ray) collector, one
batched env per worker, the residual's weights synced after every update
(:func:`make_residual_collector`) -> GAE with an asymmetric critic -> ``ClipPPOLoss`` epochs over
the residual. :func:`run_residual_training` is the loop around an algorithm's update
(:class:`ResidualAlgorithm`): resume, collect, update, log, checkpoint
(``hvla.trainers.checkpointing``). The chunk policy stays frozen and plans from the cameras
only at chunk starts; between them only the residual's MLP runs, on state the env reports
without rendering.

What torchrl lacks and is written here: the chunk policy's per-row plan cache lives in
:class:`~hvla.modules.ChunkedPolicy` (torchrl's ``MultiStepActorWrapper`` breaks on our envs, see
there), and ``EpisodeStarts`` draws training init states per row.

Layout of ``output_dir``: ``checkpoints/iter-XXXXXX/`` (the frozen policy, ``residual_actor`` and
``residual_critic`` safetensors, ``trainer_state.pt``), ``latest``, ``residual/`` (the trained
residual, :func:`~hvla.modules.residual.load_residual`), ``logs/``, ``learning_curve.png`` (per iteration, PPO) and
``success_curve.png`` (against env steps and wall time).
"""

import dataclasses
import functools
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Self

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from hvla.envs.health_transforms import HealthDistribution
from hvla.envs.refine import make_residual_env
from hvla.evaluation.plots import plot_learning_curve, plot_success_curve
from hvla.health import NUM_JOINTS
from hvla.modules import HealthConditionedVLA
from hvla.modules.residual import (
    CRITIC_INPUT_KEYS,
    RESIDUAL_LOG_PROB_KEY,
    RESIDUAL_SAMPLE_KEY,
    RESIDUAL_VALUE_KEY,
    ResidualActor,
    ResidualCritic,
    ResidualSpec,
    make_residual_actor,
    make_residual_policy,
    residual_chunk_policy,
    save_residual,
)
from hvla.objectives.ppo import add_potential_shaping
from hvla.trainers.checkpointing import check_same_settings, load_checkpoint, save_checkpoint

ACTOR_FILE, CRITIC_FILE = "residual_actor.safetensors", "residual_critic.safetensors"
#: ``--residual.collector_backend``: torchrl's multi-process collector on this machine, or its Ray collector.
COLLECTOR_BACKENDS = ("process", "ray")


@dataclass
class ResidualConfig:
    """What every residual algorithm shares: the batched arms, the health they train under, the residual, the critic's
    size, the discount and the checkpoints (``ResidualPPOConfig`` and ``ResidualSACConfig`` add their own)."""

    # Iterations (one batch of num_envs x steps_per_env transitions each, then the algorithm's updates).
    iterations: int = 300
    # Arms simulated in one batched env.
    num_envs: int = 16
    # Steps each arm takes per iteration (episodes continue across iterations).
    steps_per_env: int = 64
    # Learning rate of the residual actor.
    lr: float = 3e-4
    # Learning rate of the critic.
    critic_lr: float = 1e-3
    # Discount per env step.
    gamma: float = 0.99
    # Gradient-norm clip (null: none).
    grad_clip: float | None = 1.0
    # Coefficient c of the potential-based shaping c (gamma phi(s') - phi(s)), phi = -|bowl - plate| (m).
    shaping_coef: float = 0.0
    # The residual: hidden width, largest correction per action dim (env units), zero correction when healthy.
    hidden_dim: int = 256
    scale: float = 0.3
    gate_healthy: bool = False
    # Initial std of the residual's u (the correction's std is scale * init_std).
    init_std: float = 0.3
    # Hidden width of the critic.
    critic_hidden_dim: int = 256
    # Health per episode: the joints that may degrade, ...
    joints: tuple[int, ...] = tuple(range(NUM_JOINTS))
    # ... the numbers of degraded joints drawn from (uniformly), ...
    num_degraded: tuple[int, ...] = (1, 2)
    # ... their weakness, uniform in this range, ...
    weakness: tuple[float, float] = (0.2, 0.95)
    # ... the share of healthy episodes, ...
    healthy_probability: float = 0.1
    # ... and the share of degraded episodes whose failure strikes mid-episode (at a step in onset_steps).
    onset_probability: float = 0.0
    onset_steps: tuple[int, int] = (40, 80)
    # Step limit of an episode.
    max_episode_steps: int = 220
    # Seed of the starts, the health draws and the residual's noise.
    seed: int = 0
    # Publish a resumable checkpoint every this many iterations.
    checkpoint_every: int = 5
    # Collector processes, each stepping its own batched env (torchrl's multi-process collector, the residual's weights
    # synced after every update); 1 collects in this process.
    collector_workers: int = 1
    # Where they run: process (this machine) or ray (the Ray cluster RAY_ADDRESS names; docs/rl.md).
    collector_backend: str = "process"

    #: The flag group of this config in ``recipes/rl_refine.py`` (named in errors).
    flag_group: ClassVar[str] = "residual"
    #: What :meth:`tiny` sets beyond the shared smoke-test sizes (each algorithm's own small batches).
    tiny_settings: ClassVar[dict[str, Any]] = {}

    def __post_init__(self) -> None:
        self.require_at_least_one(
            "iterations", "num_envs", "steps_per_env", "max_episode_steps", "checkpoint_every", "collector_workers"
        )
        if self.collector_backend not in COLLECTOR_BACKENDS:
            raise ValueError(
                f"--{self.flag_group}.collector_backend must be one of {list(COLLECTOR_BACKENDS)}, got {self.collector_backend!r}"
            )
        for name in ("lr", "critic_lr"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{self.flag_group}.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"--{self.flag_group}.gamma must lie in (0, 1], got {self.gamma}")
        try:
            self.spec, self.health  # noqa: B018  (their own checks)
        except ValueError as err:
            raise ValueError(f"--{self.flag_group}.*: {err}") from None

    @classmethod
    def tiny(cls, **overrides: Any) -> Self:
        """Two iterations of 2 arms x 16 steps with small networks: checks the pipeline in seconds."""
        values = dict(
            iterations=2,
            num_envs=2,
            steps_per_env=16,
            max_episode_steps=24,
            hidden_dim=32,
            critic_hidden_dim=32,
            checkpoint_every=1,
        )
        return cls(**{**values, **cls.tiny_settings, **overrides})

    def require_at_least_one(self, *names: str) -> None:
        """ValueError naming the flag of the first of ``names`` below 1."""
        for name in names:
            if getattr(self, name) < 1:
                raise ValueError(f"--{self.flag_group}.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def spec(self) -> ResidualSpec:
        return ResidualSpec(hidden_dim=self.hidden_dim, scale=self.scale, gate_healthy=self.gate_healthy, init_std=self.init_std)

    @property
    def health(self) -> HealthDistribution:
        """The distribution each episode's health is drawn from."""
        return HealthDistribution(
            healthy_probability=self.healthy_probability,
            num_degraded=tuple(self.num_degraded),
            joints=tuple(self.joints),
            weakness=tuple(self.weakness),
            continuous=True,
            onset_probability=self.onset_probability,
            onset_steps=tuple(self.onset_steps),
        )

    def env_factory(self, policy: HealthConditionedVLA, iteration: int, *stream: int) -> Callable[[], TransformedEnv]:
        """A picklable builder of the batched training env, its starts seeded by (seed, iteration, *stream): a resumed
        run draws fresh ones, and each collector process (``stream`` = its index) its own."""
        return functools.partial(
            make_residual_env,
            self.num_envs,
            self.health,
            policy.config.backbone.image_size,
            (self.seed, iteration, *stream),
            max_episode_steps=self.max_episode_steps,
            chunk_size=policy.config.head.chunk_size,
        )

    def make_env(self, policy: HealthConditionedVLA, iteration: int) -> TransformedEnv:
        """The batched training env in this process (see :meth:`env_factory`)."""
        return self.env_factory(policy, iteration)()


@dataclass
class ResidualPPOConfig(ResidualConfig):
    """Settings of :func:`train_residual`. Defaults are the CPU run; ``tiny()`` is a smoke test."""

    # Passes over each batch.
    ppo_epochs: int = 4
    # Transitions per PPO minibatch.
    minibatch_size: int = 256
    # GAE's lambda.
    lmbda: float = 0.95
    # PPO's ratio clip.
    clip_epsilon: float = 0.2
    # Entropy bonus coefficient.
    entropy_coeff: float = 0.0

    tiny_settings: ClassVar[dict[str, Any]] = {"ppo_epochs": 2, "minibatch_size": 16}

    def __post_init__(self) -> None:
        super().__post_init__()
        self.require_at_least_one("ppo_epochs", "minibatch_size")
        if not (0 <= self.lmbda <= 1 and self.clip_epsilon > 0):
            raise ValueError(f"--residual.lmbda must lie in [0, 1] and clip_epsilon > 0; got {self.lmbda}, {self.clip_epsilon}")


@dataclass
class ResidualResult:
    iterations: int
    residual_dir: Path
    history: list[dict[str, float]]


@dataclass
class ResidualAlgorithm:
    """One algorithm's part of :func:`run_residual_training`: its actor, what it checkpoints, its update."""

    #: Logger experiment and progress-bar name.
    name: str
    actor: ResidualActor
    #: Saved as safetensors in every checkpoint (file name -> module) and loaded back on resume.
    modules: dict[str, nn.Module]
    #: One collected [num_envs, steps] batch -> the update's mean statistics.
    update: Callable[[TensorDictBase], dict[str, float]]
    #: The algorithm's trainer state beyond the modules (optimiser, buffers, ...), and how to load it back.
    state: Callable[[], dict[str, Any]]
    load_state: Callable[[dict[str, Any]], None]


def run_residual_training(
    policy: HealthConditionedVLA,
    config: ResidualConfig,
    output_dir: Path,
    algorithm: ResidualAlgorithm,
    make_collector: Callable[[int], Collector],
    logger_type: str = "csv",
) -> ResidualResult:
    """The loop every residual algorithm shares: resume, collect a batch, update, log, checkpoint; then save the residual.

    ``make_collector(iteration)`` builds the collector once the run knows where it resumes. A
    resumed run restores the modules, the algorithm's state, the RNG and the history, and starts
    fresh episodes (seeded by the iteration), so it is not bit-identical to an uninterrupted run.
    """
    history: list[dict[str, float]] = []
    current = dataclasses.asdict(config)
    defaults = dataclasses.asdict(type(config)())  # a setting added since a checkpoint was written had its default there
    state = load_checkpoint(
        output_dir,
        policy,
        algorithm.modules,
        check=lambda s: check_same_settings(output_dir, {**defaults, **s["config"]}, current, ("iterations", "checkpoint_every")),
    )
    iteration = 0
    if state is not None:
        algorithm.load_state(state)
        torch.set_rng_state(state["rng"])
        history.extend(state["history"])
        iteration = int(state["iteration"])
        print(f"resuming {output_dir} from iteration {iteration}")
    collector = make_collector(iteration)
    logger = get_logger(logger_type, logger_name=str(output_dir / "logs"), experiment_name=algorithm.name)
    progress = tqdm(total=config.iterations, initial=iteration, desc=algorithm.name.replace("_", " "), unit="iter")
    batches = iter(collector)
    started_run = time.perf_counter() - (history[-1]["wall_s"] if history else 0.0)
    try:
        while iteration < config.iterations:
            started = time.perf_counter()
            batch = next(batches)
            collected = time.perf_counter()
            record = _episode_stats(batch)
            record.update(algorithm.update(batch))
            collector.update_policy_weights_()  # collector processes act with the updated residual from the next batch
            iteration += 1
            now = time.perf_counter()
            record.update(
                iteration=iteration,
                collect_s=collected - started,
                update_s=now - collected,
                wall_s=now - started_run,
                log_std=float(algorithm.actor.log_std.detach().mean()),
            )
            record["env_steps_per_s"] = record["env_steps"] / record["collect_s"]
            record["total_env_steps"] = record["env_steps"] + (history[-1]["total_env_steps"] if history else 0)
            history.append(record)
            for name, number in record.items():
                if name != "iteration":
                    logger.log_scalar(name, number, step=iteration)
            progress.update()
            progress.set_postfix(success=f"{record['success_rate']:.0%}", steps_per_s=f"{record['env_steps_per_s']:.0f}")
            if iteration % config.checkpoint_every == 0 or iteration == config.iterations:
                state = {"iteration": iteration, "config": current, "rng": torch.get_rng_state(), "history": history}
                save_checkpoint(output_dir, f"iter-{iteration:06d}", policy, {**state, **algorithm.state()}, algorithm.modules)
    finally:
        progress.close()
        collector.shutdown()
    residual_dir = save_residual(algorithm.actor, output_dir / "residual")
    plot_success_curve(history, output_dir / "success_curve.png")
    return ResidualResult(iteration, residual_dir, history)


def train_residual(
    policy: HealthConditionedVLA, config: ResidualPPOConfig, output_dir: str | os.PathLike, logger_type: str = "csv"
) -> ResidualResult:
    """Train a residual with PPO on the frozen ``policy`` under random health; resumes from ``output_dir/latest``
    (see :func:`run_residual_training`)."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    policy.eval().requires_grad_(False)
    actor, critic = ResidualActor(config.spec), ResidualCritic(config.critic_hidden_dim)
    value = ValueOperator(critic, in_keys=CRITIC_INPUT_KEYS, out_keys=[RESIDUAL_VALUE_KEY])
    loss_module = ClipPPOLoss(
        make_residual_actor(actor),
        value,
        clip_epsilon=config.clip_epsilon,
        entropy_bonus=config.entropy_coeff > 0,
        entropy_coeff=config.entropy_coeff,
        critic_coeff=1.0,
        normalize_advantage=True,
        functional=False,
    )
    loss_module.set_keys(action=RESIDUAL_SAMPLE_KEY, sample_log_prob=RESIDUAL_LOG_PROB_KEY, value=RESIDUAL_VALUE_KEY)
    advantage = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=value, average_gae=False)
    optimizer = torch.optim.Adam(
        [{"params": list(actor.parameters()), "lr": config.lr}, {"params": list(critic.parameters()), "lr": config.critic_lr}]
    )

    algorithm = ResidualAlgorithm(
        name="residual_ppo",
        actor=actor,
        modules={ACTOR_FILE: actor, CRITIC_FILE: critic},
        update=lambda batch: _update(batch, advantage, loss_module, optimizer, config),
        state=lambda: {"optimizer": optimizer.state_dict()},
        load_state=lambda state: optimizer.load_state_dict(state["optimizer"]),
    )
    make_collector = functools.partial(make_residual_collector, config, policy, actor)
    result = run_residual_training(policy, config, output_dir, algorithm, make_collector, logger_type)
    plot_learning_curve(result.history, output_dir / "learning_curve.png")
    return result


def make_residual_collector(
    config: ResidualConfig, policy: HealthConditionedVLA, actor: ResidualActor, iteration: int
) -> Collector:
    """The exploring residual on ``config``'s batched env(s): torchrl's ``Collector`` here, or with
    ``collector_workers > 1`` its multi-process (or Ray) collector, one batched env per worker, whose
    batches stack the workers' ``[num_envs, steps]`` ones (time stays last, as GAE reads it);
    ``update_policy_weights_()`` sends the residual's new weights to the workers."""
    chunk_policy = residual_chunk_policy(policy)
    acting = make_residual_policy(chunk_policy, actor, explore=True)
    frames = config.num_envs * config.steps_per_env
    if config.collector_workers == 1:
        return Collector(
            config.make_env(policy, iteration),
            acting,
            frames_per_batch=frames,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
        )
    return Collector(
        [config.env_factory(policy, iteration, worker) for worker in range(config.collector_workers)],
        acting,
        num_collectors=config.collector_workers,
        sync=True,
        backend=config.collector_backend,
        frames_per_batch=frames * config.collector_workers,
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
    )


def _episode_stats(batch: TensorDictBase) -> dict[str, float]:
    """Episodes that ended in this batch and their success (the exploring policy's, not an evaluation)."""
    episodes = int(batch.get(("next", "done")).sum())
    successes = int(batch.get(("next", "success")).sum())
    return {"episodes": episodes, "env_steps": batch.numel(), "success_rate": successes / episodes if episodes else float("nan")}


def _update(
    batch: TensorDictBase, advantage: GAE, loss_module: ClipPPOLoss, optimizer, config: ResidualPPOConfig
) -> dict[str, float]:
    """GAE over the [num_envs, steps] batch, then ``ppo_epochs`` passes of shuffled minibatches; mean loss terms."""
    add_potential_shaping(batch, config.shaping_coef, config.gamma)
    with torch.no_grad():
        batch = advantage(batch)
    flat = batch.reshape(-1)
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    totals: dict[str, float] = {}
    steps = 0
    for _ in range(config.ppo_epochs):
        for indices in torch.randperm(flat.numel()).split(config.minibatch_size):
            losses = loss_module(flat[indices])
            loss = sum(term for name, term in losses.items() if name.startswith("loss_"))
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite PPO loss {loss.item()}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
            optimizer.step()
            steps += 1
            for name in ("loss_objective", "loss_critic", "kl_approx", "clip_fraction"):
                if name in losses.keys():
                    totals[name] = totals.get(name, 0.0) + float(losses[name].detach().mean())
            totals["loss"] = totals.get("loss", 0.0) + float(loss.detach())
    return {name: total / steps for name, total in totals.items()}
