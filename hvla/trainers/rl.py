"""On-policy refinement of a health-conditioned policy: chunk-level PPO (GAE) or GRPO-style group advantages.

:func:`refine` is the loop: a torchrl ``Collector`` of whole episodes on the refinement env
(``hvla.envs.refine``) -> advantages (``hvla.objectives.ppo``) -> PPO epochs over the policy's
trainable groups and the RL heads (``hvla.modules.rl_heads``), with checkpoints and resume
(``hvla.trainers.checkpointing``), a torchrl logger and a learning-curve PNG.

Layout of ``output_dir``: ``checkpoints/iter-XXXXXX/`` (policy, ``rl_heads.safetensors``,
``trainer_state.pt``), ``latest`` (name of the newest checkpoint, replaced atomically),
``model/`` (the refined policy), ``logs/``, ``learning_curve.png``.
"""

import dataclasses
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from torchrl.objectives.llm import MCAdvantage
from torchrl.objectives.value import GAE
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from hvla.devices import OnDevice, autocast, check_device_flags, cpu_copy, resolve_device
from hvla.envs.health_transforms import HealthDistribution
from hvla.envs.refine import PRIVILEGED_STATE_KEY, make_refine_env
from hvla.evaluation.plots import plot_learning_curve
from hvla.modules import PAPER_TRAINABLE_GROUPS, HealthConditionedVLA
from hvla.modules.rl_heads import ChunkGaussian, ValueHead, make_chunk_actor, make_exploration_policy, make_value_operator
from hvla.objectives.ppo import add_group_key, add_potential_shaping, group_advantage, make_ppo_loss, set_chunk_reward
from hvla.trainers.checkpointing import check_same_settings, load_checkpoint, save_checkpoint

HEADS_FILE = "rl_heads.safetensors"


@dataclass
class RefineConfig:
    """Settings of :func:`refine`. Defaults are the CPU run; ``tiny()`` is a smoke test."""

    # PPO iterations (one batch of episodes, then ppo_epochs passes over it).
    iterations: int = 200
    # Whole episodes collected per iteration (a multiple of group_size for "group").
    episodes_per_iteration: int = 16
    # "group": GRPO-style, (R - mean) / std of the episode returns of group_size rollouts
    # from one (task, init state, health); "gae": GAE(gamma, lmbda) with the value head.
    advantage: Literal["group", "gae"] = "group"
    # Rollouts per start in a GRPO group.
    group_size: int = 4
    # Skip groups that all failed or all succeeded (zero advantage everywhere).
    drop_uniform_groups: bool = True
    # Discount per decision (one decision is one chunk).
    gamma: float = 0.99
    # GAE's lambda.
    lmbda: float = 0.95
    # PPO's ratio clip.
    clip_epsilon: float = 0.2
    # Passes over each batch.
    ppo_epochs: int = 4
    # Decisions per PPO minibatch.
    minibatch_size: int = 32
    # Learning rate of the policy's trainable groups and the log-std.
    lr: float = 1e-4
    # Learning rate of the value head.
    critic_lr: float = 1e-3
    # AdamW weight decay.
    weight_decay: float = 0.0
    # Gradient-norm clip (null: none).
    grad_clip: float | None = 1.0
    # Initial std of the chunk Gaussian, in normalised action units.
    init_std: float = 0.1
    # Entropy bonus coefficient.
    entropy_coeff: float = 0.0
    # Hidden width of the value head.
    value_hidden_dim: int = 128
    # Coefficient c of the potential-based shaping c (gamma phi(s') - phi(s)), phi = -|bowl - plate| (m);
    # "gae" only: group advantages would normalise return differences as small as physics noise to +-1.
    shaping_coef: float = 0.0
    # Health per episode: the numbers of degraded joints drawn from (uniformly), ...
    num_degraded: tuple[int, ...] = (1, 2)
    # ... their weakness, uniform in this range, ...
    weakness: tuple[float, float] = (0.2, 0.95)
    # ... and the share of healthy episodes (the HealthDistribution of the health property).
    healthy_probability: float = 0.1
    # Step limit of an episode.
    max_episode_steps: int = 220
    # Envs stepped in parallel processes.
    num_envs: int = 1
    # Seed of the starts, the health draws and the Gaussian.
    seed: int = 0
    # Publish a resumable checkpoint every this many iterations.
    checkpoint_every: int = 10
    # Where the policy and the RL heads run: auto (cuda, else mps, else cpu), cpu, cuda, cuda:<index> or mps
    # (the simulation stays on the CPU).
    device: str = "auto"
    # fp32, or bf16 autocast of the policy in collection and in the PPO update (the Gaussian stays fp32).
    precision: str = "fp32"

    def __post_init__(self) -> None:
        check_device_flags(self.device, self.precision, "refine.")
        if self.advantage not in ("group", "gae"):
            raise ValueError(f"advantage must be 'group' or 'gae', got {self.advantage!r}")
        if self.advantage == "group" and (self.group_size < 2 or self.episodes_per_iteration % self.group_size):
            raise ValueError(
                f"group advantages need group_size >= 2 dividing episodes_per_iteration, got "
                f"{self.group_size} and {self.episodes_per_iteration}"
            )
        if self.advantage == "group" and self.shaping_coef != 0:
            raise ValueError("shaping_coef needs advantage='gae' (group advantages take the sparse success only)")

    @classmethod
    def tiny(cls, **overrides) -> "RefineConfig":
        """Two iterations of four 16-step episodes: checks the pipeline in seconds."""
        values = dict(iterations=2, episodes_per_iteration=4, group_size=2, max_episode_steps=16, ppo_epochs=2, minibatch_size=4)
        return cls(**{**values, **overrides})

    @property
    def health(self) -> HealthDistribution:
        """The distribution each episode's health is drawn from."""
        return HealthDistribution(
            healthy_probability=self.healthy_probability,
            num_degraded=tuple(self.num_degraded),
            weakness=tuple(self.weakness),
            continuous=True,
        )


class RLHeads(nn.Module):
    """The RL-specific trainable modules: the chunk Gaussian's log-std and (``"gae"`` only) the value head."""

    def __init__(self, config: RefineConfig, policy: HealthConditionedVLA) -> None:
        super().__init__()
        head = policy.config.head
        self.gaussian = ChunkGaussian(head.chunk_size, head.action_dim, config.init_std)
        self.value = ValueHead(config.value_hidden_dim) if config.advantage == "gae" else None


@dataclass
class RefineResult:
    iterations: int
    model_dir: Path
    history: list[dict[str, float]]


def refine(
    policy: HealthConditionedVLA,
    config: RefineConfig,
    output_dir: str | os.PathLike,
    trainable: Sequence[str] = PAPER_TRAINABLE_GROUPS,
    logger_type: str = "csv",
) -> RefineResult:
    """Refine ``policy`` on-policy under random health; resumes from ``output_dir/latest`` when it exists.

    Only the ``trainable`` parameter groups of the policy (default: Health Projector and action
    queries) and the RL heads train. The policy stays in eval mode throughout, so the Gaussian
    is the only randomness and the PPO ratio compares like with like. A resumed run restores
    weights, heads, optimiser, RNG and history, and starts fresh episodes (seeded by the
    iteration); incomplete GRPO groups of the interrupted run are dropped.
    """
    output_dir = Path(output_dir)
    device = resolve_device(config.device, "--refine.device")
    output_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    policy.to(device).eval()
    policy.set_trainable(trainable)
    heads = RLHeads(config, policy).to(device)
    actor = make_chunk_actor(policy, heads.gaussian)
    critic = make_value_operator(heads.value) if heads.value is not None else None
    loss_module = make_ppo_loss(actor, critic, config.clip_epsilon, config.entropy_coeff)
    groups = [
        {"params": [p for p in policy.parameters() if p.requires_grad], "lr": config.lr},
        {"params": list(heads.gaussian.parameters()), "lr": config.lr},
    ]
    if critic is not None:
        groups.append({"params": list(heads.value.parameters()), "lr": config.critic_lr})
    optimizer = torch.optim.AdamW(groups, weight_decay=config.weight_decay)
    parameters = [p for group in groups for p in group["params"]]
    history: list[dict[str, float]] = []
    iteration = _resume(output_dir, policy, heads, optimizer, config, history)
    advantage = (
        GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=critic, average_gae=False)
        if critic is not None
        else group_advantage(config.group_size, config.drop_uniform_groups)
    )

    env = make_refine_env(
        config.num_envs,
        config.health,
        policy.config.backbone.image_size,
        (config.seed, iteration),
        repeats=config.group_size if config.advantage == "group" else 1,
        max_episode_steps=config.max_episode_steps,
        chunk_size=policy.config.head.chunk_size,
    )
    collector = Collector(
        env,
        OnDevice(make_exploration_policy(actor, policy), device, config.precision),
        policy_device=device,
        env_device="cpu",
        storing_device=device,
        frames_per_batch=config.num_envs,
        total_frames=-1,
        trajs_per_batch=config.episodes_per_iteration,
        traj_format="cat",
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    logger = get_logger(logger_type, logger_name=str(output_dir / "logs"), experiment_name="rl_refine")
    progress = tqdm(total=config.iterations, initial=iteration, desc="refining", unit="iter")
    batches = iter(collector)
    try:
        while iteration < config.iterations:
            started = time.perf_counter()
            batch = set_chunk_reward(next(batches))
            collected = time.perf_counter()
            record = _episode_stats(batch, config.max_episode_steps)
            record.update(_update(batch, advantage, loss_module, optimizer, parameters, config, device))
            iteration += 1
            record.update(
                iteration=iteration,
                log_std=float(heads.gaussian.log_std.detach().mean()),
                collect_s=collected - started,
                update_s=time.perf_counter() - collected,
            )
            record["env_steps_per_s"] = record["env_steps"] / record["collect_s"]
            history.append(record)
            for name, value in record.items():
                if name != "iteration":
                    logger.log_scalar(name, value, step=iteration)
            progress.update()
            progress.set_postfix(success=f"{record['success_rate']:.0%}", loss=f"{record['loss']:.4f}")
            if iteration % config.checkpoint_every == 0 or iteration == config.iterations:
                state = {
                    "iteration": iteration,
                    "config": dataclasses.asdict(config),
                    "optimizer": cpu_copy(optimizer.state_dict()),
                    "rng": torch.get_rng_state(),
                    "history": history,
                }
                save_checkpoint(output_dir, f"iter-{iteration:06d}", policy, state, {HEADS_FILE: heads})
    finally:
        progress.close()
        collector.shutdown()
    model_dir = output_dir / "model"
    policy.save_pretrained(model_dir)
    plot_learning_curve(history, output_dir / "learning_curve.png")
    return RefineResult(iteration, model_dir, history)


def _episode_stats(batch: TensorDictBase, max_episode_steps: int) -> dict[str, float]:
    """Counts over the batch's whole episodes (the exploring policy's success, not an evaluation)."""
    episodes = int(batch.get(("next", "done")).sum())
    decisions = batch.numel()
    return {
        "episodes": episodes,
        "decisions": decisions,
        "env_steps": _env_steps(batch, max_episode_steps),
        "success_rate": float(batch.get(("next", "success")).sum()) / episodes,
    }


def _env_steps(batch: TensorDictBase, max_episode_steps: int) -> int:
    """Env steps behind the decisions (a chunk ends early with its episode), from the privileged progress."""
    before = batch.get(PRIVILEGED_STATE_KEY)[..., -1]
    after = batch.get(("next", *PRIVILEGED_STATE_KEY))[..., -1]
    return int(torch.round((after - before) * max_episode_steps).sum())


def _update(batch, advantage, loss_module, optimizer, parameters, config: RefineConfig, device: torch.device) -> dict[str, float]:
    """Advantages, then ``ppo_epochs`` passes of shuffled minibatches (forward passes under ``config.precision``);
    returns mean loss terms."""
    add_potential_shaping(batch, config.shaping_coef, config.gamma)
    with torch.no_grad(), autocast(device, config.precision):
        if isinstance(advantage, MCAdvantage):
            batch = advantage.inv(add_group_key(batch))
        else:
            batch = advantage(batch)
    totals: dict[str, float] = {}
    steps = 0
    if batch is not None:
        for _ in range(config.ppo_epochs):
            for indices in torch.randperm(batch.numel()).tensor_split(max(1, batch.numel() // config.minibatch_size)):
                with autocast(device, config.precision):
                    losses = loss_module(batch[indices])
                loss = sum(value for name, value in losses.items() if name.startswith("loss_"))
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite PPO loss {loss.item()}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
                optimizer.step()
                steps += 1
                for name in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction"):
                    if name in losses.keys():
                        totals[name] = totals.get(name, 0.0) + float(losses[name].detach().mean())
                totals["loss"] = totals.get("loss", 0.0) + float(loss.detach())
    out = {name: value / steps for name, value in totals.items()} if steps else {"loss": math.nan}
    out["trained_decisions"] = 0 if batch is None else batch.numel()
    return out


def _resume(output_dir: Path, policy, heads: RLHeads, optimizer, config: RefineConfig, history) -> int:
    """Load the latest checkpoint into the given objects; returns its iteration (0 when there is none)."""
    current = dataclasses.asdict(config)
    free = ("iterations", "num_envs", "checkpoint_every", "device", "precision")
    state = load_checkpoint(
        output_dir, policy, {HEADS_FILE: heads}, check=lambda s: check_same_settings(output_dir, s["config"], current, free)
    )
    if state is None:
        return 0
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["rng"])
    history.extend(state["history"])
    print(f"resuming {output_dir} from iteration {state['iteration']}")
    return int(state["iteration"])
